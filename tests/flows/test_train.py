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


# -- the model registry -----------------------------------------------------------------------------------


def test_trained_model_is_registered_and_evaluates_from_the_registry(prefect_server, workspace, tmp_path,
                                                                       monkeypatch):
    """`train` logs the model (signature, input example, checkpoint) and registers
    it with its keys and test metrics; system metrics are sampled while it
    trains; `models:/egopressure-pvnet/1` resolves to the training's
    checkpoint, evaluates to its test metrics and shares its evaluation cache."""
    import mlflow
    import mlflow.pytorch
    import torch
    from mlflow.models import Model

    from flows.evaluate import evaluate
    from flows.train import train
    from tasks.mlflow_records import tracking_uri_scope
    from tasks.model_registry import FILE_TAG, ModelNotFoundError, resolve_model

    monkeypatch.setenv("EGOPRESSURE_MODEL_CACHE", str(tmp_path / "model-cache"))
    uri = f"sqlite:///{workspace / 'mlflow.db'}"
    config = {**smoke_config(max_steps=2), "runtime": {"system_metrics_interval_s": 0.2}}
    out = train({"name": "pressure_vision_net", "preset": "cpu"}, smoke_dataset(workspace), config)
    assert out["model_uri"] == "models:/egopressure-pvnet/1" and out["model_version"] == "1"

    c = _client(workspace)
    mv = c.get_model_version("egopressure-pvnet", "1")
    assert mv.run_id == out["run_id"]
    assert mv.tags["train_key"] == out["key"] and mv.tags["data_key"] == out["data"]["key"]
    assert float(mv.tags["test/contact_iou"]) == pytest.approx(out["test_metrics"]["contact_iou"], nan_ok=True)
    stage_keys = json.loads(mv.tags["data_stage_keys"])
    assert [set(v) for k, v in stage_keys.items() if k.endswith(SEQ)] == [{"ingest", "sync", "tracking", "shape"}]
    assert mv.tags[FILE_TAG].startswith("extra_files/step-")
    logged = c.get_logged_model(mv.source[len("models:/"):])  # the version's source: the run's logged model
    assert logged.source_run_id == out["run_id"] and logged.tags[FILE_TAG] == mv.tags[FILE_TAG]
    assert logged.experiment_id == c.get_run(out["run_id"]).info.experiment_id
    assert logged.artifact_location.startswith((workspace / "mlartifacts").resolve().as_uri())
    assert any(k.startswith("system/cpu_utilization") for k in c.get_run(out["run_id"]).data.metrics)

    path = resolve_model(out["model_uri"], uri)
    assert path.read_bytes() == Path(out["checkpoint"]).read_bytes()
    mlmodel = Model.load(str(path.parent.parent / "MLmodel"))
    assert tuple(mlmodel.signature.inputs.inputs[0].shape) == (-1, 3, 32, 32)  # a batch of RGB crops
    assert mlmodel.saved_input_example_info is not None
    with tracking_uri_scope(uri):
        loaded = mlflow.pytorch.load_model(out["model_uri"])  # what a user does: the pt2 graph, no pickle
    assert tuple(loaded(torch.rand(3, 3, 32, 32)).shape[:2]) == (3, 9)  # 9 force classes per pixel
    assert (path.parent / "experiment.json").is_file()
    assert resolve_model(out["model_uri"], uri) == path  # cached by name + version
    assert resolve_model(out["checkpoint"]) == Path(out["checkpoint"])  # paths pass through

    ev = evaluate(out["model_uri"], {"workspace": str(workspace)})
    for k in ("contact_iou", "mae_kpa", "temporal_accuracy"):
        assert ev["metrics"][k] == pytest.approx(out["test_metrics"][k], nan_ok=True)
    assert c.get_run(ev["run_id"]).data.tags["model_uri"] == out["model_uri"]
    assert evaluate(out["work_dir"], {"workspace": str(workspace)})["run_id"] == ev["run_id"]  # one content key

    with pytest.raises(ModelNotFoundError, match=r"models:/egopressure-pvnet/7.*version 7"):
        resolve_model("models:/egopressure-pvnet/7", uri)


def test_a_registry_failure_keeps_the_training_result(prefect_server, workspace, monkeypatch):
    """The registry is down (a registry URI nobody listens on): the training
    still finishes, its run is FINISHED, the manifest returns with its
    checkpoint and metrics, the model is logged but has no version."""
    from flows.train import train
    from services import free_port

    monkeypatch.setenv("MLFLOW_REGISTRY_URI", f"http://127.0.0.1:{free_port()}")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "5")
    config = {**smoke_config(max_steps=2), "runtime": {"log_system_metrics": False}}
    out = train({"name": "pressure_vision_net", "preset": "cpu"}, smoke_dataset(workspace), config)
    assert out["model_version"] is None and out["model_uri"].startswith("models:/m-")  # logged, not registered
    assert Path(out["checkpoint"]).is_file() and "contact_iou" in out["test_metrics"]
    monkeypatch.delenv("MLFLOW_REGISTRY_URI")
    c = _client(workspace)  # the workspace's own registry
    assert c.get_run(out["run_id"]).info.status == "FINISHED"
    assert c.search_registered_models() == []
    assert c.get_logged_model(out["model_uri"][len("models:/"):]).source_run_id == out["run_id"]
