"""`train(model, dataset, config)`: train one pressure model on annotated
stores as a cached task (`tasks.learn.train_model`).

- `model`: a registry name ("pressure_vision_net", "pressure_vision_net_keypoints",
  "pressure_former"), or {"name", "preset", "overrides"} (`ModelSpec`);
  {"name": ..., "preset": "cpu"} takes the CPU preset of the benchmarks.
- `dataset`: {"workspace": <folder>, "sequences": [...] (optional: every
  sequence with a `shape` stage), "split": {...} (`SplitConfig`), and any
  `DatasetConfig` field (crop, crop_size, keypoints, mesh, ...)}.
- `config`: {"train": `TrainConfig` fields, "loss": ..., "eval": ...,
  "batch_size", "num_workers", "runtime": {"mlflow_tracking_uri",
  "mlflow_experiment", "torch_threads", "run_name", "register_model" (default
  True: log the trained model and register it, `tasks.model_registry`),
  "log_system_metrics" (default True), "system_metrics_interval_s" (default 10)}}.

The checkpoint is keyed by data + config + code: the same call twice trains
once; a killed training started again resumes from its latest checkpoint in
the same MLflow run. Returns the task's manifest as a dict (with `model_uri`,
`models:/egopressure-pvnet/<version>` etc., and `model_version`; None when
not registered).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger

from flows.runtime import workspace_dirs
from tasks.learn import results_table, train_model


def experiment_dict(model: str | dict, dataset: dict, config: dict | None = None) -> tuple[str, list | None, dict, dict]:
    """(workspace, sequences, ExperimentConfig as a dict, runtime) from the flow's arguments."""
    from egopressure.learn.experiment import ExperimentConfig, ModelSpec

    config = dict(config or {})
    runtime = dict(config.pop("runtime", {}) or {})
    data = dict(dataset)
    if "workspace" not in data:
        raise ValueError("dataset: 'workspace' (the folder whose store holds the annotated sequences) is required")
    workspace = str(Path(data.pop("workspace")).resolve())
    sequences = data.pop("sequences", None)
    split = data.pop("split", {})
    if isinstance(model, str):
        model = {"name": model}
    model = dict(model)
    if model.get("preset") == "cpu":
        spec = ModelSpec.cpu(model["name"], **model.get("overrides", {}))
    else:
        spec = ModelSpec.model_validate(model)
    exp = ExperimentConfig.model_validate({"model": spec.model_dump(mode="json"), "data": data, "split": split,
                                           **config})
    return workspace, (list(sequences) if sequences is not None else None), exp.model_dump(mode="json"), runtime


def tracking_uri_for(workspace: str, runtime: dict) -> str:
    import os

    ws = workspace_dirs(workspace)
    return runtime.get("mlflow_tracking_uri") or os.environ.get("MLFLOW_TRACKING_URI") or ws.mlflow_uri


def _flag(runtime: dict, name: str, default: bool) -> bool:
    """A boolean runtime option (true/false, also as the strings a CLI `--set` may give)."""
    v = runtime.get(name, default)
    if isinstance(v, str) and v.lower() in ("true", "false", "1", "0", "yes", "no"):
        return v.lower() in ("true", "1", "yes")
    if not isinstance(v, bool):
        raise ValueError(f"config.runtime.{name}: expected true or false, got {v!r}")
    return v


@flow(name="train", log_prints=True)
def train(model: Any, dataset: dict, config: dict | None = None) -> dict:
    """Train `model` on `dataset` with `config` (see the module docstring)."""
    logger = get_run_logger()
    workspace, sequences, exp, runtime = experiment_dict(model, dataset, config)
    uri = tracking_uri_for(workspace, runtime)
    task = train_model.with_options(result_storage=workspace_dirs(workspace).results_dir)
    manifest = task.submit(workspace, sequences, exp, uri, runtime.get("mlflow_experiment", "egopressure-train"),
                           runtime.get("torch_threads"), runtime.get("run_name"),
                           _flag(runtime, "register_model", True), _flag(runtime, "log_system_metrics", True),
                           float(runtime.get("system_metrics_interval_s", 10.0))).result()
    logger.info("\n" + results_table([{"name": exp["model"]["name"], "metrics": manifest.test_metrics}],
                                     f"train {manifest.key[:12]} (MLflow run {manifest.run_id}"
                                     + (f", model {manifest.model_uri})" if manifest.model_uri else ")")))
    return asdict(manifest)


def run_train(model: Any, dataset: dict, config: dict | None = None) -> dict:
    """Call the flow (CLI entry point)."""
    return train(model, dataset, config)
