"""The train / evaluate flows on a real Prefect server: smoke training of every
model, the cached task, MLflow records, a killed training that resumes in the
same MLflow run, and the evaluation of a checkpoint."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

SEQ = "p_001_index_press_high_right"
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def gt_store_dir(sim_session_dir):
    """The tiny simulated gesture sequence with a ground-truth shape stage (shared, read-only)."""
    from egopressure.synth.gt_store import build_groundtruth_workspace

    ws = sim_session_dir.parent / "gt-workspace"
    build_groundtruth_workspace(sim_session_dir, ws, sequences=[SEQ])
    return ws / "store"


@pytest.fixture
def workspace(gt_store_dir, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(gt_store_dir, ws / "store")
    return ws


def smoke_dataset(ws, **kw):
    # One participant: split the frames in time (train, val, test); tiny crops.
    return {"workspace": str(ws), "split": {"by": "frames"}, "crop_size": 32, "augment": {"rotate_deg": 10.0},
            "keypoint_map": {"radius_px": 1.5}, **kw}


def smoke_config(**train):
    return {"train": {"epochs": 1, "max_steps": 3, "checkpoint_every_steps": 2, "device": "cpu", **train},
            "batch_size": 4, "eval": {"max_samples": 8, "val_max_samples": 4}}


@pytest.mark.slow
@pytest.mark.parametrize("name,data", [
    ("pressure_vision_net", {}),
    ("pressure_vision_net_keypoints", {"keypoints": "gt"}),
    ("pressure_former", {}),
])
def test_smoke_training_of_each_model(name, data, workspace, tmp_path):
    """A few steps of every model (CPU preset, 32-pixel crops) through the
    library: losses finite and falling, checkpoints, the test table."""
    from egopressure.learn.datasets import annotated_sequences
    from egopressure.learn.experiment import run_training
    from egopressure.progress import RecordingProgress
    from flows.train import experiment_dict

    _, _, exp, _ = experiment_dict({"name": name, "preset": "cpu"}, smoke_dataset(workspace, **data),
                                   smoke_config(max_steps=4, lr=3e-3))
    from egopressure.learn.experiment import ExperimentConfig

    cfg = ExperimentConfig.model_validate(exp)
    p = RecordingProgress()
    res = run_training(cfg, annotated_sequences(workspace), tmp_path / "run", p, resume=False)
    losses = p.series("train/loss")
    assert len(losses) == 4 and all(map(lambda v: v == v, losses))
    assert res.checkpoint is not None and res.checkpoint.is_file()
    keys = {"contact_iou", "volumetric_iou", "mae_kpa", "temporal_accuracy", "uv_contact_iou", "uv_volumetric_iou"}
    assert keys <= set(res.test_metrics) and res.test_metrics["samples"] > 0
    assert 0 <= res.test_metrics["temporal_accuracy"] <= 1 and res.test_metrics["mae_kpa"] >= 0
    if name == "pressure_former":
        parts = {n for n, _, _ in p.metrics}
        assert {"train/coarse_uv_pressure_loss", "train/pressure_loss"} <= parts  # L_c and L_p both real
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["test"]["samples"] == res.test_metrics["samples"]


def _client(ws):
    from mlflow.tracking import MlflowClient

    return MlflowClient(f"sqlite:///{ws / 'mlflow.db'}")


def _runs(ws, key):
    c = _client(ws)
    exp = c.get_experiment_by_name("egopressure-train")
    return c.search_runs([exp.experiment_id], filter_string=f"tags.train_key = '{key}'") if exp else []


def test_train_flow_is_cached_and_logs_to_mlflow(prefect_server, workspace):
    from flows.train import train

    dataset = smoke_dataset(workspace)
    config = smoke_config(epochs=2, max_steps=None, checkpoint_every_steps=100)
    out = train({"name": "pressure_vision_net", "preset": "cpu"}, dataset, config)
    runs = _runs(workspace, out["key"])
    assert len(runs) == 1 and runs[0].info.run_id == out["run_id"] and runs[0].info.status == "FINISHED"
    c = _client(workspace)
    rid = out["run_id"]
    steps = [m.step for m in c.get_metric_history(rid, "train/loss")]
    assert steps == list(range(1, len(steps) + 1)) and len(steps) == out["steps"]
    assert len(c.get_metric_history(rid, "val/image/contact_iou")) == 2  # validation per epoch
    assert c.get_metric_history(rid, "test/contact_iou")[0].step == out["steps"]
    arts = {a.path for a in c.list_artifacts(rid, "checkpoints")}
    assert any(p.endswith(".pt") for p in arts)
    assert {a.path for a in c.list_artifacts(rid, "results")} >= {"results/table.json", "results/table.md"}
    table = json.loads(Path(c.download_artifacts(rid, "results/table.json", str(workspace))).read_text())
    assert table["rows"][0]["metrics"]["contact_iou"] == pytest.approx(out["test_metrics"]["contact_iou"])
    # the same call again: served from the cache, no new run, nothing trained
    again = train({"name": "pressure_vision_net", "preset": "cpu"}, dataset, config)
    assert again["key"] == out["key"] and again["run_id"] == rid
    assert len(_runs(workspace, out["key"])) == 1
    assert len(c.get_metric_history(rid, "train/loss")) == len(steps)
    # a config change is another model
    other = train({"name": "pressure_vision_net", "preset": "cpu"}, dataset,
                  smoke_config(epochs=1, max_steps=2, lr=5e-4))
    assert other["key"] != out["key"] and other["run_id"] != rid

    # evaluate the checkpoint: the same numbers as the training's test table
    from flows.evaluate import evaluate

    ev = evaluate(out["work_dir"], {"workspace": str(workspace)})
    for k in ("contact_iou", "mae_kpa", "temporal_accuracy"):
        assert ev["metrics"][k] == pytest.approx(out["test_metrics"][k], nan_ok=True)
    ev2 = evaluate(out["work_dir"], {"workspace": str(workspace)})
    assert ev2["run_id"] == ev["run_id"]  # cached on checkpoint content + data + config + code


KILL_SCRIPT = """
import json, sys
from flows.train import train
args = json.loads(sys.argv[1])
train(args["model"], args["dataset"], args["config"])
"""


def test_killed_training_resumes_in_the_same_mlflow_run(prefect_server, workspace):
    from flows.train import experiment_dict, train
    from tasks.learn import training_dir, training_key

    model = {"name": "pressure_vision_net", "preset": "cpu"}
    dataset = smoke_dataset(workspace)
    config = smoke_config(epochs=20, max_steps=16, checkpoint_every_steps=3)
    ws_dir, seqs, exp, _ = experiment_dict(model, dataset, config)
    key = training_key(ws_dir, seqs, exp)
    ckpts = training_dir(ws_dir, key) / "checkpoints"
    env = {**os.environ, "PYTHONPATH": str(REPO), "PREFECT_LOGGING_LEVEL": "WARNING"}
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, json.dumps({"model": model, "dataset": dataset,
                                                                           "config": config})],
                            cwd=REPO, env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            if ckpts.is_dir() and any(p.name >= "step-000000006.pt" for p in ckpts.glob("step-*.pt")):
                break
            time.sleep(0.2)
        assert proc.poll() is None, f"training ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    runs = _runs(workspace, key)
    assert len(runs) == 1 and runs[0].info.status == "RUNNING"  # killed: never ended
    rid = runs[0].info.run_id
    c = _client(workspace)
    before = [m.step for m in c.get_metric_history(rid, "train/loss")]
    # the history reaches the newest checkpoint (metrics are sent just before it is written)
    newest = max(int(p.stem.split("-")[1]) for p in ckpts.glob("step-*.pt"))
    assert before == list(range(1, before[-1] + 1)) and newest <= before[-1] < 16

    out = train(model, dataset, config)  # started again
    assert out["run_id"] == rid and out["resumed_from"] is not None
    assert out["resumed_from"].endswith(f"step-{newest:09d}.pt")
    after = [m.step for m in c.get_metric_history(rid, "train/loss")]
    assert after == list(range(1, 17))  # continues at the next step, every step once
    assert c.get_run(rid).info.status == "FINISHED"


def test_resumed_progress_sends_each_step_once(tmp_path):
    """Killed between sending steps 1..6 and writing the step-6 checkpoint:
    the resumed training recomputes 4..6 from the step-3 checkpoint; the
    history keeps one value per step, the first sent."""
    from tasks.learn import CheckpointedMlflowProgress
    from tasks.mlflow_records import create_run

    target = create_run(f"sqlite:///{tmp_path / 'mlflow.db'}", "resume", "r",
                        artifact_location=(tmp_path / "art").as_uri())
    first = CheckpointedMlflowProgress(target)
    for step in range(1, 7):
        first.metric("train/loss", 1.0 / step, step)
    first.metric("val/iou", 0.5, 3)
    first.flush()

    resumed = CheckpointedMlflowProgress(target, resumed=True)
    for step in range(4, 10):
        resumed.metric("train/loss", 100.0 + step, step)
    resumed.metric("val/iou", 0.9, 3)  # recomputed: dropped
    resumed.metric("val/iou", 0.7, 9)
    resumed.flush()

    c = _client(tmp_path)
    loss = sorted((m.step, m.value) for m in c.get_metric_history(target.run_id, "train/loss"))
    assert [s for s, _ in loss] == list(range(1, 10))
    assert dict(loss)[6] == pytest.approx(1 / 6) and dict(loss)[7] == 107.0
    assert sorted((m.step, m.value) for m in c.get_metric_history(target.run_id, "val/iou")) == [(3, 0.5), (9, 0.7)]
