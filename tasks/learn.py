"""Prefect tasks of the learning flows: training, evaluation, dataset
statistics, release export and import. Thin wrappers: the work is in
`egopressure.learn` / `egopressure.io.release*`; here are cache keys, MLflow
runs and logging.

Cache keys are content keys. A trained model's key hashes the data (the
stage keys of every sequence it reads: ingest, sync, tracking, shape and
pose predictions), the experiment config and the code version (the
source of every library module the learning tasks reach through imports,
`LEARN_CODE`'s import closure: Prefect's TASK_SOURCE would not see the
library). Training writes into `<workspace>/training/<key>/` and logs into
one MLflow run tagged `train_key=<key>`:

- metrics are buffered and sent just before a checkpoint is written (and at
  the end), so the run's history holds at least the steps its latest
  checkpoint covers; a killed training, started again, resumes from that
  checkpoint in the *same* run, drops the recomputed steps the history
  already holds, and continues it at the next step: every step once;
- every checkpoint is logged as an artifact under `checkpoints/`; when the
  local folder is gone, the latest one is downloaded from the run first;
- at the end: the test metrics (`test/<name>` at the last step), the table
  (`results/table.json`, `results/table.md`) and the resolved config;
- while it trains, MLflow's system metrics (`system/cpu_utilization_percentage`,
  memory, disk, network, GPU with pynvml) every `system_metrics_interval_s`;
- last, the trained model: logged into the run (`mlflow.pytorch.log_model`,
  with its signature, an input example of 2 training samples, and the step
  checkpoint + experiment.json) and registered as a version of
  `egopressure-pvnet` / `egopressure-pressureformer` (`tasks.model_registry`)
  tagged with the training key, the data keys and the test metrics. A failed
  registration is a warning, never a failed training: the manifest then has
  `model_version` None (and `model_uri` the logged model's, if that part
  worked).
"""

from __future__ import annotations

import json
import os
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import CachePolicy

from egopressure.codeversion import closure_hash
from egopressure.configbase import canonical_json, content_hash
from tasks.mlflow_records import (MlflowProgress, MlflowTarget, create_run, end_run, mlflow_client,
                                   start_system_metrics, stop_system_metrics)

LEARN_CODE = ("egopressure.learn.experiment", "egopressure.learn.datasets", "egopressure.learn.models",
              "egopressure.learn.statistics")
"""The library modules the learning tasks call; their import closure is a trained model's code version."""


def learn_code_version() -> str:
    return closure_hash(LEARN_CODE)


# -- inputs -----------------------------------------------------------------------------------------


def load_sequences(workspace: str, sequences: list[str] | None, need_predictions: bool = False):
    from egopressure.learn.datasets import annotated_sequences

    return annotated_sequences(workspace, sequences, need_predictions)


def experiment_config(experiment: dict):
    from egopressure.learn.experiment import ExperimentConfig

    return ExperimentConfig.model_validate(experiment)


def training_key(workspace: str, sequences: list[str] | None, experiment: dict) -> str:
    """The content key of a trained model (see the module docstring)."""
    from egopressure.learn.datasets import dataset_key

    cfg = experiment_config(experiment)
    need = cfg.data.keypoints == "predicted" or cfg.data.mesh == "predicted"
    seqs = load_sequences(workspace, sequences, need)
    return cfg.key(dataset_key(seqs, cfg.data, cfg.split), learn_code_version())


def training_dir(workspace: str, key: str) -> Path:
    return Path(workspace) / "training" / key


@dataclass
class TrainCachePolicy(CachePolicy):
    """Cache on the training key; a key whose training folder lost its
    metrics.json is never a hit."""

    kind: str = "train"

    def compute_key(self, task_ctx, inputs: dict[str, Any], flow_parameters: dict[str, Any], **kwargs: Any) -> str:
        key = training_key(inputs["workspace"], inputs.get("sequences"), inputs["experiment"])
        if not (training_dir(inputs["workspace"], key) / "metrics.json").is_file():
            return f"{self.kind}-{key}-{uuid.uuid4().hex}"  # not finished here: run (and resume) it
        return f"{self.kind}-{key}"


# -- MLflow ------------------------------------------------------------------------------------------


class CheckpointedMlflowProgress(MlflowProgress):
    """`MlflowProgress` that sends buffered metrics only when asked (`flush()`:
    the trainer calls it just before it writes a checkpoint, and at the end),
    and logs checkpoints as artifacts under `checkpoints/`.

    With `resumed=True` (a run continued after a kill) a metric whose step the
    run's history already holds is dropped: the steps between the last
    checkpoint and the kill were sent once, and the resumed training, which
    recomputes them, must not send them twice."""

    def __init__(self, target: MlflowTarget | None, prefect_logger: Any = None, resumed: bool = False):
        super().__init__(target, prefect_logger, flush_every=10**9)
        self._resumed = resumed
        self._logged_through: dict[str, int] = {}

    def artifact(self, path: str, kind: str = "") -> None:
        super().artifact(path, "checkpoints" if kind == "checkpoint" else kind)

    def flush(self) -> None:
        if self._resumed and self.client is not None and self._buffer:
            for key in {m.key for m in self._buffer} - self._logged_through.keys():
                steps = [m.step for m in self.client.get_metric_history(self.target.run_id, key)]
                self._logged_through[key] = max(steps, default=-1)
            self._buffer = [m for m in self._buffer if m.step > self._logged_through[m.key]]
        super().flush()


def find_run(uri: str, experiment: str, tag: str, value: str):
    """The newest run of `experiment` with tags.<tag> = value, or None."""
    client = mlflow_client(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    runs = client.search_runs([exp.experiment_id], filter_string=f"tags.{tag} = '{value}'",
                              order_by=["attributes.start_time DESC"], max_results=1)
    return runs[0] if runs else None


def restore_checkpoints_from_mlflow(target: MlflowTarget, checkpoint_dir: Path) -> Path | None:
    """Download the run's latest `checkpoints/step-*.pt` into `checkpoint_dir`
    when the folder has none; returns the restored file or None."""
    from egopressure.learn.models import latest_checkpoint

    if latest_checkpoint(checkpoint_dir) is not None:
        return None
    client = mlflow_client(target.tracking_uri)
    arts = [a.path for a in client.list_artifacts(target.run_id, "checkpoints") if a.path.endswith(".pt")]
    if not arts:
        return None
    latest = sorted(arts)[-1]  # step-%09d.pt sorts by step
    checkpoint_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=checkpoint_dir) as tmp:
        local = Path(client.download_artifacts(target.run_id, latest, tmp))
        dst = checkpoint_dir / local.name
        os.replace(local, dst)
    return dst


def results_table(rows: list[dict], title: str) -> str:
    """A markdown table of metric rows (percent for IoUs/accuracies, kPa for MAE)."""
    cols = ["contact_iou", "volumetric_iou", "mae_kpa", "temporal_accuracy", "uv_contact_iou", "uv_volumetric_iou"]
    head = ["model"] + [c for c in cols if any(c in r["metrics"] for r in rows)]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["name"]]
        for c in head[1:]:
            v = r["metrics"].get(c)
            cells.append("" if v is None else (f"{v:.2f}" if c == "mae_kpa" else f"{100 * v:.2f}"))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("IoUs and temporal accuracy in %, MAE in kPa.")
    return "\n".join(lines) + "\n"


def _log_results(progress: MlflowProgress, name: str, metrics: dict, extra: dict) -> None:
    with tempfile.TemporaryDirectory() as d:
        table = {"rows": [{"name": name, "metrics": metrics}], **extra}
        (Path(d) / "table.json").write_text(json.dumps(table, indent=2, sort_keys=True, default=float))
        (Path(d) / "table.md").write_text(results_table(table["rows"], name))
        progress.artifact(str(Path(d) / "table.json"), "results")
        progress.artifact(str(Path(d) / "table.md"), "results")


# -- tasks -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainManifest:
    """What a training task returns (small: paths, keys, metrics)."""

    key: str
    run_id: str
    tracking_uri: str
    work_dir: str
    checkpoint: str | None
    test_metrics: dict[str, float]
    data: dict = field(default_factory=dict)
    resumed_from: str | None = None
    steps: int = 0
    model_uri: str | None = None
    """`models:/<name>/<version>` of the registered model (or the logged model's
    `models:/<id>` when only the registration failed); None: not logged."""
    model_version: str | None = None
    """The registered version; None when not registered."""


def _set_threads(n: int | None) -> None:
    if n:
        import torch

        torch.set_num_threads(int(n))


def model_tags(key: str, cfg, data: dict, sequences: list, test_metrics: dict[str, float], run_id: str
               ) -> dict[str, str]:
    """The registered version's tags: the training key, the dataset key, every
    sequence's stage keys (JSON {sequence: {stage: key}}), the model kind and
    run, and the test metrics (`test/<name>`)."""
    stages = {s.name: {r.stage: r.key for r in (s.ingest, s.sync, s.tracking, s.shape, s.pose_prediction)
                       if r is not None} for s in sequences}
    tags = {"train_key": key, "data_key": str(data.get("key", "")), "model": cfg.model.name, "run_id": run_id,
            "data_stage_keys": canonical_json(stages)}
    tags.update({f"test/{k}": repr(float(v)) for k, v in test_metrics.items()})
    return tags


def register_trained_model(target: MlflowTarget, cfg, key: str, result, data, sequences: list, logger: Any,
                           register: bool = True) -> tuple[str | None, str | None]:
    """Log (and register) the trained model of `result` (`tasks.model_registry.log_pressure_model`);
    (model_uri, version), or (None, None) with a warning naming the reason when
    that fails: the training's result is kept either way."""
    from egopressure.learn.datasets import collate
    from tasks.model_registry import RegistrationError, log_pressure_model

    if result.checkpoint is None:
        logger.warning(f"train {key[:12]}: no checkpoint: the model is not logged to MLflow")
        return None, None
    try:
        n = min(2, len(data.train))
        batch = collate([data.train[i] for i in range(n)])  # a real training batch: input example + signature
        reg = log_pressure_model(target, cfg, result.checkpoint, result.files["experiment"], batch,
                                 model_tags(key, cfg, result.data, sequences, result.test_metrics, target.run_id),
                                 register=register, step=result.fit.step)
    except RegistrationError as e:  # logged into the run; the registry failed
        logger.warning(f"train {key[:12]}: the model was not registered in MLflow's registry: {e}")
        return e.logged.model_uri, None
    except Exception as e:  # noqa: BLE001 - the registry must never cost the training
        logger.warning(f"train {key[:12]}: the model was not {'registered' if register else 'logged'} in MLflow "
                       f"({target.tracking_uri}): {type(e).__name__}: {e}")
        return None, None
    finally:
        data.train.close()
    logger.info(f"train {key[:12]}: model {reg.model_uri}" + ("" if reg.version else " (logged, not registered)"))
    return reg.model_uri, reg.version


@task(name="train-model", cache_policy=TrainCachePolicy(), persist_result=True, retries=0)
def train_model(workspace: str, sequences: list[str] | None, experiment: dict, tracking_uri: str,
                mlflow_experiment: str = "egopressure-train", torch_threads: int | None = None,
                run_name: str | None = None, register_model: bool = True, log_system_metrics: bool = True,
                system_metrics_interval_s: float = 10.0) -> TrainManifest:
    """Train (or resume) one experiment (see the module docstring).
    `register_model`: log and register the trained model; `log_system_metrics`:
    sample system metrics every `system_metrics_interval_s` seconds while it trains."""
    from egopressure.learn.datasets import build_datasets
    from egopressure.learn.experiment import run_training

    logger = get_run_logger()
    _set_threads(torch_threads)
    cfg = experiment_config(experiment)
    key = training_key(workspace, sequences, experiment)
    work = training_dir(workspace, key)
    work.mkdir(parents=True, exist_ok=True)
    run = find_run(tracking_uri, mlflow_experiment, "train_key", key)
    if run is not None:
        target = MlflowTarget(tracking_uri, run.info.run_id)
        mlflow_client(tracking_uri).update_run(run.info.run_id, status="RUNNING")
        restored = restore_checkpoints_from_mlflow(target, work / "checkpoints")
        logger.info(f"train {key[:12]}: continuing MLflow run {run.info.run_id}"
                    + (f" (checkpoint {restored.name} restored from MLflow)" if restored else ""))
    else:
        art = (Path(workspace).resolve() / "mlartifacts").as_uri() if tracking_uri.startswith("sqlite:") else None
        target = create_run(tracking_uri, mlflow_experiment, run_name or f"{cfg.model.name} {key[:8]}",
                            tags={"train_key": key, "model": cfg.model.name, "flow": "train"},
                            artifact_location=art)
        MlflowProgress(target).params(cfg.model_dump(mode="json"))
    progress = CheckpointedMlflowProgress(target, logger, resumed=run is not None)
    seqs = load_sequences(workspace, sequences, cfg.data.keypoints == "predicted" or cfg.data.mesh == "predicted")
    monitor = start_system_metrics(target, resumed=run is not None,
                                   interval_s=system_metrics_interval_s) if log_system_metrics else None
    try:
        data = build_datasets(seqs, cfg.data, cfg.split)
        result = run_training(cfg, seqs, work, progress, resume=True, data=data)
        progress.flush()
        _log_results(progress, cfg.model.name, result.test_metrics, {"key": key, "data": result.data})
        progress.artifact(result.files["experiment"], "config")
        progress.artifact(result.files["metrics"], "results")
        model_uri, model_version = register_trained_model(target, cfg, key, result, data, seqs, logger,
                                                          register=register_model)
        stop_system_metrics(monitor)
        end_run(target, "FINISHED")
    except BaseException:
        stop_system_metrics(monitor)
        progress.flush()  # what is logged stays; the run remains RUNNING/FAILED for the next attempt
        end_run(target, "FAILED")
        raise
    return TrainManifest(key, target.run_id, tracking_uri, str(work),
                         str(result.checkpoint) if result.checkpoint else None, result.test_metrics, result.data,
                         str(result.fit.resumed_from) if result.fit.resumed_from else None, result.fit.step,
                         model_uri, model_version)


def _file_digest(path: Path) -> str:
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def resolve_checkpoint(checkpoint: str) -> Path:
    from egopressure.learn.models import latest_checkpoint

    p = Path(checkpoint)
    if p.is_dir():
        found = latest_checkpoint(p) or latest_checkpoint(p / "checkpoints")
        if found is None:
            raise FileNotFoundError(f"{p}: no step checkpoints")
        return found
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p}: no such file")
    return p


def evaluation_key(checkpoint: str, workspace: str, sequences: list[str] | None, experiment: dict) -> str:
    from egopressure.learn.datasets import dataset_key

    cfg = experiment_config(experiment)
    seqs = load_sequences(workspace, sequences, cfg.data.keypoints == "predicted" or cfg.data.mesh == "predicted")
    return content_hash(canonical_json({"checkpoint": _file_digest(resolve_checkpoint(checkpoint)),
                                        "data": dataset_key(seqs, cfg.data, cfg.split),
                                        "eval": cfg.eval.model_dump(mode="json"), "code": learn_code_version()}))


@dataclass
class EvalCachePolicy(CachePolicy):
    """Cache on checkpoint content + data + evaluation config + code."""

    kind: str = "evaluate"

    def compute_key(self, task_ctx, inputs: dict[str, Any], flow_parameters: dict[str, Any], **kwargs: Any) -> str:
        return f"{self.kind}-" + evaluation_key(inputs["checkpoint"], inputs["workspace"], inputs.get("sequences"),
                                                 inputs["experiment"])


@task(name="evaluate-model", cache_policy=EvalCachePolicy(), persist_result=True, retries=0)
def evaluate_model(checkpoint: str, workspace: str, sequences: list[str] | None, experiment: dict,
                   tracking_uri: str, mlflow_experiment: str = "egopressure-evaluate",
                   torch_threads: int | None = None, model_uri: str | None = None) -> dict:
    """Evaluate a checkpoint on the test participants; one MLflow run with the metrics and the table.
    `model_uri`: the registered model the checkpoint came from (a tag of the run; not in the cache key)."""
    from egopressure.learn.experiment import run_evaluation

    logger = get_run_logger()
    _set_threads(torch_threads)
    cfg = experiment_config(experiment)
    path = resolve_checkpoint(checkpoint)
    key = evaluation_key(checkpoint, workspace, sequences, experiment)
    art = (Path(workspace).resolve() / "mlartifacts").as_uri() if tracking_uri.startswith("sqlite:") else None
    target = create_run(tracking_uri, mlflow_experiment, f"evaluate {cfg.model.name} {path.name}",
                        tags={"eval_key": key, "checkpoint": str(path), "model": cfg.model.name, "flow": "evaluate",
                              **({"model_uri": model_uri} if model_uri else {})},
                        artifact_location=art)
    progress = MlflowProgress(target, logger)
    progress.params(cfg.model_dump(mode="json"))
    seqs = load_sequences(workspace, sequences, cfg.data.keypoints == "predicted" or cfg.data.mesh == "predicted")
    try:
        metrics = run_evaluation(path, cfg, seqs, progress)
        progress.flush()
        _log_results(progress, cfg.model.name, metrics, {"key": key, "checkpoint": str(path)})
        end_run(target, "FINISHED")
    except BaseException:
        progress.flush()
        end_run(target, "FAILED")
        raise
    logger.info(f"evaluate {path.name}: " + ", ".join(f"{k}={v:.4f}" for k, v in metrics.items()))
    return {"key": key, "run_id": target.run_id, "checkpoint": str(path), "metrics": metrics, "model_uri": model_uri}


@task(name="dataset-statistics", persist_result=False, retries=0)
def dataset_statistics_task(workspace: str, sequences: list[str] | None, out_dir: str, tracking_uri: str,
                            mlflow_experiment: str = "egopressure-statistics", cfg: dict | None = None) -> dict:
    """The dataset statistics report (PNG plots + JSON summary), logged to MLflow."""
    from egopressure.learn.statistics import StatisticsConfig, dataset_statistics

    logger = get_run_logger()
    seqs = load_sequences(workspace, sequences)
    files, summary = dataset_statistics(seqs, out_dir, StatisticsConfig.model_validate(cfg or {}))
    art = (Path(workspace).resolve() / "mlartifacts").as_uri() if tracking_uri.startswith("sqlite:") else None
    target = create_run(tracking_uri, mlflow_experiment, "dataset statistics", tags={"flow": "statistics"},
                        artifact_location=art)
    progress = MlflowProgress(target, logger)
    for k, v in summary.get("scalars", {}).items():
        progress.metric(k, v)
    for name, path in files.items():
        progress.artifact(path, "statistics")
    progress.flush()
    end_run(target, "FINISHED")
    return {"run_id": target.run_id, "files": files, "scalars": summary.get("scalars", {})}


# -- release ----------------------------------------------------------------------------------------------


@task(name="import-release", task_run_name="import-{sequence}", persist_result=False, retries=0)
def import_release_task(release_root: str, sequence: str, workspace: str, cfg: dict | None = None,
                        session: str | None = None) -> dict:
    """Import one release sequence into the workspace's store as `<session>/<sequence>`
    (content-keyed: unchanged files publish nothing)."""
    from egopressure.io.release_import import ImportConfig, import_release_sequence
    from egopressure.io.store import Workspace

    res = import_release_sequence(release_root, sequence, Workspace(workspace), ImportConfig.model_validate(cfg or {}),
                                  session=session)
    return {k: {"key": v.key, "computed": v.computed} for k, v in res.items()}


__all__ = ["CheckpointedMlflowProgress", "EvalCachePolicy", "TrainCachePolicy", "TrainManifest",
           "dataset_statistics_task", "evaluate_model", "evaluation_key", "find_run",
           "import_release_task", "learn_code_version", "model_tags", "register_trained_model",
           "restore_checkpoints_from_mlflow", "results_table",
           "train_model", "training_dir", "training_key"]
