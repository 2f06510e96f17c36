"""process_session's cache across flow runs, on the lab's Prefect server,
MLflow server and Dask workers (tests/e2e/conftest.py): three flow runs of
the quick pipeline on one tiny session count the stages that really ran."""

from __future__ import annotations

import os

import pytest

from egopressure.config import load_config
from egopressure.io.store import Workspace
from egopressure.stages.registry import STAGES, stages_for
from flows.process_session import run_process_session

pytestmark = [pytest.mark.services, pytest.mark.slow]

PARTICIPANT = 301
SESSION = f"lab-{PARTICIPANT}"
CALIBRATION_CHANGE = "calibration.weight_betas=0.003"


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


def test_incremental_reruns_count_real_executions(lab, tmp_path):
    """(1) everything runs, in the lab's Dask worker processes, logging to its
    MLflow server; (2) the same again, on an in-process cluster of threads, is
    all cached; (3) the β-calibration's config and one raw IR frame of the
    gesture sequence changed: exactly the calibration, what depends on it,
    and every stage of the gesture sequence run again."""
    import cv2

    session = lab.session("s301", PARTICIPANT, into=tmp_path)
    calib, gesture = lab.sequences(PARTICIPANT)
    assert "calibration" in calib and "calibration" not in gesture
    per_sequence = {calib: stages_for(True), gesture: stages_for(False)}
    ws_dir = tmp_path / "ws"
    ws = Workspace(ws_dir)
    experiment = f"incremental-{tmp_path.name}"
    base = [f"runtime.mlflow_tracking_uri={lab.env['MLFLOW_TRACKING_URI']}", f"runtime.mlflow_experiment={experiment}",
            "runtime.torch_threads=1"]
    on_the_lab = [f"runtime.dask_address={lab.scheduler.url}"]
    everything = sorted((s, st) for s in per_sequence for st in per_sequence[s])
    assert set(per_sequence[calib]) == {"ingest", "sync", "tracking", "init", "calibration"}
    assert set(per_sequence[gesture]) == set(STAGES) - {"calibration"}

    rows = run_process_session(session, ws_dir, load_config(overrides=base + on_the_lab, preset="quick"))
    assert _ran(rows) == everything
    ids = _write_ids(ws)
    pids = {ws.sequence(s).info(st).computed_by.split(":")[1] for s, st in everything}
    assert str(os.getpid()) not in pids, "stages must run in the worker processes, not the flow's"
    check_mlflow_records(lab.env["MLFLOW_TRACKING_URI"], experiment, ws_dir, calib, gesture)
    assert (ws_dir / "reports" / f"{SESSION}-qa" / "report.html").is_file()

    # 2. unchanged config, separate flow run on threads (runtime is not in any key): all cached
    rows = run_process_session(session, ws_dir, load_config(
        overrides=base + ["runtime.processes=false", "runtime.n_workers=2"], preset="quick"))
    assert _ran(rows) == [] and {r["state"] for r in rows} == {"Cached"}
    assert _write_ids(ws) == ids

    # 3. the calibration's config changed (it re-runs, and the pose taking its betas with what follows), and
    #    one IR count of the gesture sequence's raw data (all of its stages re-run); nothing else
    assert downstream("calibration") == {"calibration", "pose", "shape", "qa", "export"}
    ir = session / gesture / "cam-3" / "ir" / "000002.png"
    img = cv2.imread(str(ir), -1)
    img[0, 0] ^= 1  # new content, same outcome
    ir.unlink()  # a hard link to the lab's base session: write a new file, never into the shared one
    cv2.imwrite(str(ir), img)
    rows = run_process_session(session, ws_dir, load_config(overrides=base + on_the_lab + [CALIBRATION_CHANGE],
                                                            preset="quick"))
    expected = sorted({(calib, "calibration")} | {(gesture, st) for st in per_sequence[gesture]})
    assert _ran(rows) == expected
    now = _write_ids(ws)  # keyed by sequence id <session>/<sequence>
    rewritten = {(f"{SESSION}/{seq}", st) for seq, st in expected}
    for key, wid in ids.items():
        assert (now[key] == wid) == (key not in rewritten), key


def check_mlflow_records(uri: str, experiment: str, ws, calib: str, gesture: str) -> None:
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
    assert parent.data.params["runtime.torch_threads"] == "1"   # params = resolved config
    assert parent.data.params["pose.render.crop_schedule"] == "[[24, 4]]"  # ... with the preset applied
    assert parent.info.status == "FINISHED"
    assert [a.path for a in client.list_artifacts(parent.info.run_id, "config")] == ["config/config.yaml"]
    for child in children:
        assert child.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert child.data.tags["participant"] == f"p_{PARTICIPANT:03d}"
        assert child.data.metrics["ingest/frames_d"] > 0     # stage summary metrics
        assert child.data.metrics["tracking/tracked_share"] > 0.9
        assert child.data.params["ingest.compression"] == "none"
    by_seq = {c.data.tags["sequence"]: c for c in children}
    assert set(by_seq) == {calib, gesture}
    assert by_seq[calib].data.metrics["calibration/frames_fitted"] > 0
    assert by_seq[gesture].data.metrics["pose/frames_annotated"] > 0
    g = by_seq[gesture]
    assert {"qa/L_M/overall/init", "qa/L_M/overall/shape", "qa/L_D/with_contact/pose"} <= set(g.data.metrics)
    arts = {a.path for d in ("qa", "meshes") for a in client.list_artifacts(g.info.run_id, d)}
    stem = f"{SESSION}--{gesture}"  # files of a sequence are named by its id: two sessions never collide
    assert "qa/table.json" in arts and f"qa/{stem}_views.png" in arts
    assert any(a.startswith(f"meshes/{stem}_t") and a.endswith(".ply") for a in arts)
    report = {a.path for a in client.list_artifacts(parent.info.run_id, "qa_report")}
    assert "qa_report/report.html" in report
    import trimesh

    ply = client.download_artifacts(g.info.run_id, next(a for a in arts if a.endswith(".ply")), str(ws / "dl"))
    assert trimesh.load(ply, process=False).vertices.shape == (778, 3)
