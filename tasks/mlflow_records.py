"""MLflow and Prefect logging for stage tasks: a `Progress` that forwards the
library's metrics to an MLflow run and its messages to the Prefect logger.

Runs are addressed by id through `MlflowClient` (not the thread-local active
run stack), so a task on any Dask worker, thread or process, logs into the
sequence's nested run that the flow created.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from egopressure.progress import Progress

log = logging.getLogger("egopressure.tasks")


@dataclass(frozen=True)
class MlflowTarget:
    """Where a task logs: a tracking URI and a run id."""

    tracking_uri: str
    run_id: str


def mlflow_client(uri: str):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri)


def create_run(uri: str, experiment: str, name: str, tags: dict[str, str] | None = None,
               parent_run_id: str | None = None, artifact_location: str | None = None) -> MlflowTarget:
    """Create an MLflow run (nested under `parent_run_id` if given).

    `artifact_location` applies when the experiment is created here; with a
    sqlite backend pass one (MLflow's default is ./mlruns in the current
    directory)."""
    from mlflow.utils.mlflow_tags import MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME

    client = mlflow_client(uri)
    exp = client.get_experiment_by_name(experiment)
    exp_id = exp.experiment_id if exp is not None else _create_experiment(client, experiment, artifact_location)
    all_tags = {MLFLOW_RUN_NAME: name, **(tags or {})}
    if parent_run_id:
        all_tags[MLFLOW_PARENT_RUN_ID] = parent_run_id
    run = client.create_run(exp_id, tags=all_tags, run_name=name)
    return MlflowTarget(uri, run.info.run_id)


def _create_experiment(client, name: str, artifact_location: str | None) -> str:
    try:
        return client.create_experiment(name, artifact_location=artifact_location)
    except Exception:  # created concurrently by another process
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def end_run(target: MlflowTarget, status: str = "FINISHED") -> None:
    mlflow_client(target.tracking_uri).set_terminated(target.run_id, status=status)


class MlflowProgress(Progress):
    """Buffers metrics and sends them with `log_batch`; call `flush()` at the end.

    Metric names are prefixed with the stage name by the caller (`child`)."""

    def __init__(self, target: MlflowTarget | None, prefect_logger: Any = None, flush_every: int = 500):
        self.target = target
        self.client = mlflow_client(target.tracking_uri) if target else None
        self.logger = prefect_logger or log
        self.flush_every = flush_every
        self._buffer: list = []
        self._last_advance = 0.0

    def metric(self, name: str, value: float, step: int | None = None) -> None:
        if self.client is None:
            return
        from mlflow.entities import Metric

        self._buffer.append(Metric(_clean(name), float(value), int(time.time() * 1000), int(step or 0)))
        if len(self._buffer) >= self.flush_every:
            self.flush()

    def params(self, params: dict[str, Any], prefix: str = "") -> None:
        if self.client is None:
            return
        from mlflow.entities import Param

        flat = _flatten(params, prefix)
        items = [Param(_clean(k), str(v)[:6000]) for k, v in flat.items()]
        for i in range(0, len(items), 100):
            self.client.log_batch(self.target.run_id, params=items[i:i + 100])

    def message(self, text: str) -> None:
        self.logger.info(text)

    def advance(self, what: str, done: int, total: int) -> None:
        now = time.monotonic()
        if done >= total or now - self._last_advance > 5.0:
            self._last_advance = now
            self.logger.info(f"{what}: {done}/{total}")

    def artifact(self, path: str, kind: str = "") -> None:
        """Log a file, or a folder's files, under `kind`."""
        if self.client is None or not Path(path).exists():
            return
        if Path(path).is_dir():
            self.client.log_artifacts(self.target.run_id, path, artifact_path=kind or None)
        else:
            self.client.log_artifact(self.target.run_id, path, artifact_path=kind or None)

    def flush(self) -> None:
        if self.client is None or not self._buffer:
            return
        batch, self._buffer = self._buffer, []
        for i in range(0, len(batch), 1000):
            self.client.log_batch(self.target.run_id, metrics=batch[i:i + 1000])


def _clean(name: str) -> str:
    # MLflow allows alphanumerics, _ - . space / only.
    return "".join(c if c.isalnum() or c in "_-. /" else "_" for c in name)


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out
