"""MLflow and Prefect logging for stage tasks: a `Progress` that forwards the
library's metrics to an MLflow run and its messages to the Prefect logger.

Runs are addressed by id through `MlflowClient` (not the thread-local active
run stack), so a task on any Dask worker, thread or process, logs into the
sequence's nested run that the flow created. Also here: `StageProgress`, the
view a stage task hands its stage (one prefix, growing steps, summaries apart
from series); `start_system_metrics`, MLflow's system-metrics monitor on a run
addressed by id; and `tracking_uri_scope`, for the few MLflow calls that only
exist in the fluent API (logging and registering models).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from egopressure.progress import Prefixed, Progress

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


# -- the fluent API's process-wide tracking URI --------------------------------------------------------

_FLUENT_LOCK = threading.RLock()


@contextmanager
def tracking_uri_scope(uri: str, experiment_id: str | None = None) -> Iterator[None]:
    """Point MLflow's fluent API (`mlflow.pytorch.log_model`, `mlflow.register_model`,
    `mlflow.artifacts.download_artifacts` of `models:/` URIs) at `uri`, and at
    `experiment_id` when given, for the duration, then restore what was set
    before, the `MLFLOW_TRACKING_URI` environment variable included
    (`mlflow.set_tracking_uri` writes it).

    Those calls read a process-wide URI, not an argument: every use here holds
    one lock, so two tasks of one process (threads of a Dask worker) never log
    into each other's server. The experiment matters to `log_model(run_id=...)`:
    without an active run MLflow files the logged model under the *current*
    experiment (the Default one, artifacts in ./mlruns), not the run's. Runs
    stay addressed by id (`MlflowClient`)."""
    import mlflow
    from mlflow.tracking import fluent
    from mlflow.tracking._tracking_service import utils as tracking_utils

    with _FLUENT_LOCK:
        saved_uri = tracking_utils._tracking_uri
        saved_env = os.environ.get("MLFLOW_TRACKING_URI")
        saved_exp = fluent._active_experiment_id
        mlflow.set_tracking_uri(uri)
        if experiment_id is not None:
            fluent._active_experiment_id = experiment_id
        try:
            yield
        finally:
            fluent._active_experiment_id = saved_exp
            tracking_utils._tracking_uri = saved_uri
            if saved_env is None:
                os.environ.pop("MLFLOW_TRACKING_URI", None)
            else:
                os.environ["MLFLOW_TRACKING_URI"] = saved_env


# -- system metrics ---------------------------------------------------------------------------------------


def start_system_metrics(target: MlflowTarget | None, resumed: bool = False, interval_s: float = 10.0):
    """Sample CPU, memory, disk, network (and GPU where `pynvml` is installed)
    into the run as `system/...` metrics every `interval_s` seconds, from a
    background thread, until `stop_system_metrics` (or the run ends); None
    when there is no run or the monitor cannot start (psutil missing: logged).

    MLflow's `start_run(log_system_metrics=True)` needs a fluent active run;
    runs here are created by id, so this starts the monitor that option
    starts (`SystemMetricsMonitor`) on the run id and tracking URI directly.
    A resumed run continues the `system/` steps after its last one. The
    `MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL` environment variable overrides
    `interval_s`."""
    if target is None:
        return None
    try:
        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

        monitor = SystemMetricsMonitor(target.run_id, sampling_interval=interval_s, resume_logging=resumed,
                                       tracking_uri=target.tracking_uri)
    except Exception as e:  # noqa: BLE001 - monitoring must never stop a training
        log.warning(f"MLflow system metrics are off for run {target.run_id}: {type(e).__name__}: {e}")
        return None
    monitor.start()
    return monitor


def stop_system_metrics(monitor) -> None:
    """Stop a `start_system_metrics` monitor and send what it sampled last."""
    if monitor is not None:
        monitor.finish()


# -- one stage's metrics ------------------------------------------------------------------------------------


class StageProgress(Prefixed):
    """The progress a stage task hands its stage (and through which it logs the
    stage's result metrics), in front of the run's sinks:

    - names carry the stage's prefix once: `loss_total` and `pose/loss_total`
      both become `pose/loss_total` (the fitting library already prefixes its
      series with the stage name; prefixing again gave `pose/pose/...`);
    - a series' steps only grow within the stage's run: when a series (one
      metric name with steps) reports a step at or below its previous one, as a
      per-batch counter that starts again at 0 does, the series continues after
      its last step (a running offset per name), so a loss curve never jumps
      back;
    - a summary value (no step) of a name that also has a series goes to
      `<stage>/final/<name>` instead of onto the curve at step 0, and a summary
      reported twice with the same value (by the stage, then by the task from
      its result) is sent once.
    """

    def __init__(self, parent: Progress, stage: str):
        super().__init__(parent, stage)
        self.stage = stage
        self._raw_last: dict[str, int] = {}  # the last step the stage reported, per series
        self._sent_last: dict[str, int] = {}  # the last step sent, per series
        self._offset: dict[str, int] = {}
        self._summaries: dict[str, float] = {}

    def name(self, name: str) -> str:
        """`name` with the stage prefix, once."""
        return name if name.startswith(self.stage + "/") else f"{self.stage}/{name}"

    def metric(self, name: str, value: float, step: int | None = None) -> None:
        key = self.name(name)
        if step is None:
            if key in self._sent_last:
                key = f"{self.stage}/final/{key[len(self.stage) + 1:]}"
            v = float(value)
            old = self._summaries.get(key)
            if old is not None and (old == v or (math.isnan(old) and math.isnan(v))):
                return
            self._summaries[key] = v
            self.parent.metric(key, v, None)
            return
        step = int(step)
        last = self._raw_last.get(key)
        if last is not None and step <= last:
            self._offset[key] = self._sent_last[key] + 1 - step
        self._raw_last[key] = step
        sent = step + self._offset.get(key, 0)
        self._sent_last[key] = sent
        self.parent.metric(key, value, sent)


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
