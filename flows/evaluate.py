"""`evaluate(checkpoint, dataset, config)`: evaluate a trained checkpoint on
the test participants of annotated stores (cached on checkpoint content +
data + evaluation config + code), and `dataset_report(dataset)`: the dataset
statistics (plots + JSON, logged to MLflow).

`checkpoint`: a step checkpoint file, a training folder
(`<workspace>/training/<key>/`) or its `checkpoints/` folder, or a registered
model, `models:/egopressure-pvnet/<version>` (or `models:/<name>@<alias>`):
`tasks.model_registry.resolve_model` downloads that version's step checkpoint
and experiment.json once (from the registry of the run's tracking URI) and
evaluate reads them like a training folder's; its cache key is the
checkpoint's content, so a version and its training folder share one cached
evaluation. The experiment
(model, crops, split) is read from the training folder's `experiment.json`
when it is there; `dataset` (as in `flows.train`) and `config` override it.
"""

from __future__ import annotations

import json
from pathlib import Path

from prefect import flow, get_run_logger

from flows.runtime import workspace_dirs
from flows.train import experiment_dict, tracking_uri_for
from tasks.learn import dataset_statistics_task, evaluate_model, resolve_checkpoint, results_table
from tasks.model_registry import is_model_uri, resolve_model


def _saved_experiment(checkpoint: str) -> dict | None:
    path = resolve_checkpoint(checkpoint)
    for d in (path.parent, path.parent.parent):
        f = d / "experiment.json"
        if f.is_file():
            return json.loads(f.read_text())
    return None


@flow(name="evaluate", log_prints=True)
def evaluate(checkpoint: str, dataset: dict, config: dict | None = None) -> dict:
    """Evaluate `checkpoint` on `dataset` (see the module docstring)."""
    logger = get_run_logger()
    config = dict(config or {})
    model_uri = None
    if is_model_uri(checkpoint):
        if "workspace" not in dataset:
            raise ValueError("dataset: 'workspace' (the folder whose store holds the annotated sequences) is required")
        registry = tracking_uri_for(str(Path(dataset["workspace"]).resolve()), dict(config.get("runtime") or {}))
        model_uri, checkpoint = checkpoint, str(resolve_model(checkpoint, registry))
        logger.info(f"evaluate {model_uri}: {checkpoint}")
    saved = _saved_experiment(checkpoint) or {}
    model = config.pop("model", None) or saved.get("model")
    if model is None:
        raise ValueError(f"evaluate: {checkpoint} has no experiment.json beside it; pass config={{'model': ...}}")
    data = {**saved.get("data", {}), "split": saved.get("split", {}), **dataset}
    base = {k: saved[k] for k in ("eval", "batch_size", "num_workers", "loss", "train") if k in saved}
    workspace, sequences, exp, runtime = experiment_dict(model, data, {**base, **config})
    uri = tracking_uri_for(workspace, runtime)
    task = evaluate_model.with_options(result_storage=workspace_dirs(workspace).results_dir)
    out = task.submit(str(Path(checkpoint).resolve()), workspace, sequences, exp, uri,
                      runtime.get("mlflow_experiment", "egopressure-evaluate"), runtime.get("torch_threads"),
                      model_uri).result()
    logger.info("\n" + results_table([{"name": exp["model"]["name"], "metrics": out["metrics"]}],
                                     f"evaluate {Path(out['checkpoint']).name}"))
    return out


@flow(name="dataset-report", log_prints=True)
def dataset_report(dataset: dict, out_dir: str | None = None, config: dict | None = None) -> dict:
    """The dataset statistics of the annotated sequences of `dataset["workspace"]`."""
    workspace = str(Path(dataset["workspace"]).resolve())
    runtime = dict((config or {}).get("runtime", {}) or {})
    uri = tracking_uri_for(workspace, runtime)
    out = out_dir or str(Path(workspace) / "reports" / "statistics")
    return dataset_statistics_task(workspace, dataset.get("sequences"), out, uri,
                                   runtime.get("mlflow_experiment", "egopressure-statistics"),
                                   (config or {}).get("statistics"))


def run_evaluate(checkpoint: str, dataset: dict, config: dict | None = None) -> dict:
    return evaluate(checkpoint, dataset, config)
