"""process_session on a real Prefect server: caching across flow runs,
MLflow records, and a LocalCluster with two worker processes."""

import pytest

from egopressure.config import load_config
from egopressure.io.store import Workspace
from egopressure.stages import STAGES, stages_for
from flows.process_session import run_process_session

# A harmless config change per stage, to test per-stage invalidation.
CHANGE = {
    "ingest": "ingest.gap_factor=1.6",
    "sync": "sync.pad_mode=linear",
    "tracking": "tracking.pose.max_reprojection_error_px=0.9",
    "init": "init.min_box_px=11.0",
    "calibration": "calibration.weight_betas=0.003",
    "pose": "pose.weight_temporal=0.004",
    "shape": "shape.weight_normal=0.11",
    "qa": "qa.max_mpjpe_mm=31.0",
    "export": "export.png_compression=4",
}
CALIB, GESTURE = SEQS = ["p_001_calibration_routine_right", "p_001_index_press_high_right"]
PER_SEQUENCE = {CALIB: stages_for(True), GESTURE: stages_for(False)}
"""The stages each sequence gets: β-calibration on the calibration sequence, pose and what follows on the others."""
QUICK = "quick"
"""The preset with the fitting stages' budget cut (configs/presets/quick.yaml)."""


def downstream(stage: str) -> set[str]:
    """`stage` and every stage that depends on it (pose depends on the other sequence's calibration)."""
    out = {stage}
    for name, entry in STAGES.items():  # in pipeline order: upstream entries come first
        if out & set(entry.upstream):
            out.add(name)
    return out


def _write_ids(ws: Workspace) -> dict:
    return {(seq, st): ws.sequence(seq).info(st).write_id for seq in ws.sequences() for st in ws.sequence(seq).stages()}


def _ran(rows):
    return sorted((r["sequence"], r["stage"]) for r in rows if r["status"] == "ran")


def test_incremental_reruns_count_real_executions(prefect_server, mlflow_server, sim_session, tmp_path):
    """Three flow runs of the quick pipeline on the tiny session: (1) everything
    runs, in two Dask worker processes, logging to an MLflow server; (2) the
    same again is all cached; (3) the β-calibration's config and one raw IR
    frame of the gesture sequence changed: exactly the calibration, what
    depends on it, and every stage of the gesture sequence run again."""
    import os

    tiny_session = sim_session
    ws_dir = tmp_path / "ws"
    ws = Workspace(ws_dir)
    base = ["runtime.n_workers=2", f"runtime.mlflow_tracking_uri={mlflow_server.url}",
            f"runtime.mlflow_experiment=incremental-{tmp_path.name}"]
    everything = sorted((s, st) for s in SEQS for st in PER_SEQUENCE[s])
    assert set(PER_SEQUENCE[CALIB]) == {"ingest", "sync", "tracking", "init", "calibration"}
    assert set(PER_SEQUENCE[GESTURE]) == set(STAGES) - {"calibration"}

    rows = run_process_session(tiny_session, ws_dir, load_config(overrides=base + ["runtime.processes=true"],
                                                                 preset=QUICK))
    assert _ran(rows) == everything
    ids = _write_ids(ws)
    pids = {ws.sequence(s).info(st).computed_by.split(":")[1] for s, st in everything}
    assert str(os.getpid()) not in pids, "stages must run in the worker processes, not the flow's"
    check_mlflow_records(mlflow_server.url, f"incremental-{tmp_path.name}", ws_dir)
    assert (ws_dir / "reports" / "synthetic-session-qa" / "report.html").is_file()

    # 2. unchanged config, separate flow run (threads this time: runtime is not in any key): all cached
    rows = run_process_session(tiny_session, ws_dir, load_config(overrides=base, preset=QUICK))
    assert _ran(rows) == [] and {r["state"] for r in rows} == {"Cached"}
    assert _write_ids(ws) == ids

    # 3. the calibration's config changed (it re-runs, and the pose taking its betas with what follows), and
    #    one IR count of the gesture sequence's raw data (all of its stages re-run); nothing else
    affected = downstream("calibration")
    assert affected == {"calibration", "pose", "shape", "qa", "export"}
    ir = tiny_session / GESTURE / "cam-3" / "ir" / "000002.png"
    import cv2
    img = cv2.imread(str(ir), -1)
    img[0, 0] ^= 1  # new content, same outcome
    cv2.imwrite(str(ir), img)
    rows = run_process_session(tiny_session, ws_dir, load_config(overrides=base + [CHANGE["calibration"]],
                                                                 preset=QUICK))
    expected = sorted({(CALIB, "calibration")} | {(GESTURE, st) for st in PER_SEQUENCE[GESTURE]})
    assert _ran(rows) == expected
    now = _write_ids(ws)
    for key, wid in ids.items():
        assert (now[key] == wid) == (key not in expected), key


def test_every_stage_change_invalidates_what_depends_on_it():
    """The CHANGE map covers every stage, each override is valid and changes
    exactly its own section's hash (what the cache keys on)."""
    assert set(CHANGE) == set(STAGES)
    base = load_config(preset=QUICK).stage_hashes()
    for stage, item in CHANGE.items():
        changed = load_config(overrides=[item], preset=QUICK).stage_hashes()
        assert {k for k in base if base[k] != changed[k]} == {STAGES[stage].section}


def check_mlflow_records(uri: str, experiment: str, ws) -> None:
    """One MLflow run per flow run (params = the resolved config, the config
    file as an artifact), one nested run per sequence with its stages' metrics."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(parents) == 1 and len(children) == 2
    parent = parents[0]
    assert parent.data.params["runtime.n_workers"] == "2"       # params = resolved config
    assert parent.data.params["pose.render.crop_schedule"] == "[[24, 4]]"  # ... with the preset applied
    assert parent.info.status == "FINISHED"
    assert [a.path for a in client.list_artifacts(parent.info.run_id, "config")] == ["config/config.yaml"]
    for child in children:
        assert child.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert child.data.tags["participant"] == "p_001"
        assert child.data.metrics["ingest/frames_d"] > 0     # stage summary metrics
        assert child.data.metrics["tracking/tracked_share"] > 0.9
        assert child.data.params["ingest.compression"] == "lzf"
    by_seq = {c.data.tags["sequence"]: c for c in children}
    assert set(by_seq) == set(SEQS)
    assert by_seq[CALIB].data.metrics["calibration/frames_fitted"] > 0
    assert by_seq[GESTURE].data.metrics["pose/frames_annotated"] > 0
    g = by_seq[GESTURE]
    assert {"qa/L_M/overall/init", "qa/L_M/overall/shape", "qa/L_D/with_contact/pose"} <= set(g.data.metrics)
    arts = {a.path for d in ("qa", "meshes") for a in client.list_artifacts(g.info.run_id, d)}
    assert "qa/table.json" in arts and f"qa/{GESTURE}_views.png" in arts
    assert any(a.startswith(f"meshes/{GESTURE}_t") and a.endswith(".ply") for a in arts)
    report = {a.path for a in client.list_artifacts(parent.info.run_id, "qa_report")}
    assert "qa_report/report.html" in report
    import trimesh

    ply = client.download_artifacts(g.info.run_id, next(a for a in arts if a.endswith(".ply")), str(ws / "dl"))
    assert trimesh.load(ply, process=False).vertices.shape == (778, 3)
