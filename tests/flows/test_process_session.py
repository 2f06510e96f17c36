"""process_session on a real Prefect server: caching across flow runs,
MLflow records, and a LocalCluster with two worker processes."""

import pytest

from egopressure.config import load_config
from egopressure.io.store import Workspace
from egopressure.stages import STAGES
from flows.process_session import run_process_session

# A harmless config change per stage, to test per-stage invalidation.
CHANGE = {
    "ingest": "ingest.gap_factor=1.6",
    "sync": "sync.pad_mode=linear",
    "tracking": "tracking.pose.max_reprojection_error_px=0.9",
    "init": "init.min_box_px=11.0",
}
SEQS = ["p_001_calibration_routine_right", "p_001_index_press_high_right"]


def _write_ids(ws: Workspace) -> dict:
    return {(seq, st): ws.sequence(seq).info(st).write_id for seq in ws.sequences() for st in ws.sequence(seq).stages()}


def _ran(rows):
    return sorted((r["sequence"], r["stage"]) for r in rows if r["status"] == "ran")


def test_incremental_reruns_count_real_executions(prefect_server, sim_session, tmp_path):
    tiny_session = sim_session
    ws_dir = tmp_path / "ws"
    ws = Workspace(ws_dir)
    base = ["runtime.n_workers=2"]
    seqs = SEQS
    everything = sorted((s, st) for s in seqs for st in STAGES)

    rows = run_process_session(tiny_session, ws_dir, load_config(overrides=base))
    assert _ran(rows) == everything
    ids = _write_ids(ws)

    # 1. unchanged config, separate flow run: every stage served from cache
    rows = run_process_session(tiny_session, ws_dir, load_config(overrides=base))
    assert _ran(rows) == [] and {r["state"] for r in rows} == {"Cached"}
    assert _write_ids(ws) == ids

    # 2. one stage's config changed: that stage and everything after it re-run, nothing before it
    names = list(STAGES)
    target = names[1] if len(names) > 1 and names[1] in CHANGE else names[0]
    rows = run_process_session(tiny_session, ws_dir, load_config(overrides=base + [CHANGE[target]]))
    downstream = names[names.index(target):]
    assert _ran(rows) == sorted((s, st) for s in seqs for st in downstream)
    now = _write_ids(ws)
    for (seq, st), wid in ids.items():
        assert (now[(seq, st)] == wid) == (st not in downstream)

    # 3. raw content changed in one sequence: all of its stages re-run, the other sequence is cached
    ir = tiny_session / seqs[1] / "cam-3" / "ir" / "000002.png"
    import cv2
    img = cv2.imread(str(ir), -1)
    img[0, 0] ^= 1  # one IR count in one pixel: new content, same outcome
    cv2.imwrite(str(ir), img)
    rows = run_process_session(tiny_session, ws_dir, load_config(overrides=base + [CHANGE[target]]))
    assert _ran(rows) == sorted((seqs[1], st) for st in STAGES)


def test_mlflow_records_one_run_per_flow_and_nested_per_sequence(prefect_server, sim_session_dir, tmp_path):
    tiny_session = sim_session_dir
    from mlflow.tracking import MlflowClient

    ws = tmp_path / "ws"
    run_process_session(tiny_session, ws, load_config(overrides=["ingest.workers=1"]))
    client = MlflowClient(f"sqlite:///{ws / 'mlflow.db'}")
    exp = client.get_experiment_by_name("egopressure")
    runs = client.search_runs([exp.experiment_id])
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(parents) == 1 and len(children) == 2
    parent = parents[0]
    assert parent.data.params["ingest.workers"] == "1"       # params = resolved config
    assert parent.info.status == "FINISHED"
    assert [a.path for a in client.list_artifacts(parent.info.run_id, "config")] == ["config/config.yaml"]
    for child in children:
        assert child.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert child.data.tags["participant"] == "p_001"
        assert child.data.metrics["ingest/frames_d"] > 0     # stage summary metrics
        assert child.data.metrics["tracking/tracked_share"] > 0.9
        assert child.data.params["ingest.compression"] == "lzf"
    assert {c.data.tags["sequence"] for c in children} == set(SEQS)


def test_local_cluster_with_two_worker_processes(prefect_server, mlflow_server, sim_session_dir, tmp_path):
    tiny_session = sim_session_dir
    import os

    ws = tmp_path / "ws"
    cfg = load_config(overrides=["runtime.processes=true", "runtime.n_workers=2",
                                 f"runtime.mlflow_tracking_uri={mlflow_server.url}"])
    rows = run_process_session(tiny_session, ws, cfg)
    assert {r["status"] for r in rows} == {"ran"}
    w = Workspace(ws)
    pids = {w.sequence(s).info("ingest").computed_by.split(":")[1] for s in w.sequences()}
    assert str(os.getpid()) not in pids, "stages must run in the worker processes, not the flow's"
    from mlflow.tracking import MlflowClient

    client = MlflowClient(mlflow_server.url)
    runs = client.search_runs([client.get_experiment_by_name("egopressure").experiment_id],
                              filter_string="tags.session = 'synthetic-session'")
    assert len(runs) >= 3 and all(r.info.status == "FINISHED" for r in runs)
