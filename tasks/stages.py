"""Prefect tasks: one thin wrapper per stage of the registry
(`egopressure.stages.registry`).

Each task's cache key is the stage key (upstream keys + its config + its
code version, see `egopressure.stages.contract`) in its store slot, so changing
`pose.lr` re-runs pose and what follows, and nothing upstream; the result it
persists is the small `StageResult` manifest, never arrays. The slot is part
of the cache key because stage keys are content keys: two sessions with equal
inputs have equal keys, but each cached manifest references its own slot's
file. A key whose output is gone from the store is not trusted: the policy
then returns a fresh key and the stage recomputes. No algorithm lives here.
"""

from __future__ import annotations

import logging
import os
import uuid
from dataclasses import dataclass
from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import CachePolicy

from egopressure.config import PipelineConfig
from egopressure.configbase import content_hash
from egopressure.io.store import SequenceStore
from egopressure.progress import Tee
from egopressure.stages.contract import RawRef, StageRef, StageResult
from egopressure.stages.registry import STAGES
from egopressure.stages.registry import stage as stage_entry
from tasks.mlflow_records import MlflowProgress, MlflowTarget, StageProgress
from tasks import model_registry  # noqa: F401  (registers models:/ URIs for assets.models.*: egopressure.assets.model_path)
from tasks.progress_artifacts import ProgressArtifact, progress_key


def as_ref(value: Any) -> StageRef | RawRef:
    """Upstream values arrive as StageResult (from futures) or refs."""
    if isinstance(value, StageResult):
        return value.ref
    if isinstance(value, (StageRef, RawRef)):
        return value
    raise TypeError(f"upstream must be a StageResult, StageRef or RawRef, got {type(value).__name__}")


def stage_config(name: str, cfg: dict):
    """Validate a stage's config section from its JSON form."""
    section = stage_entry(name).section
    model = PipelineConfig.model_fields[section].annotation
    return model.model_validate(cfg)


def as_refs(name: str, upstream: dict[str, Any]) -> dict[str, StageRef | RawRef | None]:
    """Upstream refs by argument name; None only where the stage allows it."""
    optional = stage_entry(name).optional
    out = {}
    for k, v in upstream.items():
        if v is None and k not in optional:
            raise TypeError(f"stage {name}: upstream {k!r} is None")
        out[k] = None if v is None else as_ref(v)
    return out


def expected_key(name: str, upstream: dict[str, Any], cfg: dict) -> str:
    by_name = as_refs(name, upstream)
    refs = [by_name[k] for k in stage_entry(name).upstream if by_name.get(k) is not None]  # the stage's order
    return stage_entry(name).definition.key(refs, stage_config(name, cfg))


def cache_key(stage: str, stage_key: str, sequence_id: str) -> str:
    """Prefect's cache key of `stage` with `stage_key` in the slot of `sequence_id`
    (`<session>/<sequence>`, hashed: result storage names files by the key)."""
    return f"{stage}-{stage_key}-{content_hash(sequence_id)[:12]}"


@dataclass
class StageCachePolicy(CachePolicy):
    """Cache on the stage key in its slot; a key the store does not hold is never a hit."""

    stage: str = ""

    def compute_key(self, task_ctx, inputs: dict[str, Any], flow_parameters: dict[str, Any], **kwargs: Any) -> str:
        stage_key = expected_key(self.stage, inputs["upstream"], inputs["cfg"])
        store = SequenceStore.at(inputs["store_root"], inputs["sequence"])
        key = cache_key(self.stage, stage_key, store.id)
        if not store.has(self.stage, stage_key) and _record_exists(task_ctx, key):
            # A cached manifest whose output is gone from the store: recompute.
            return f"{key}-stale-{uuid.uuid4().hex}"
        return key


def _record_exists(task_ctx, key: str) -> bool:
    try:
        return bool(task_ctx.result_store.exists(key))
    except Exception:
        return True  # unknown: do not trust a cache hit


def _set_torch_threads(n: int | None, host_threads: int | None = None) -> int | None:
    """Set torch's intra-op threads (process-wide) for one task and return the
    count: `n` (runtime.torch_threads) when given; else, on a Dask worker, that
    worker's share of its cores (`_worker_torch_threads`); else `host_threads`
    (the flow host's rule, `flows.runtime.torch_threads`); None: left as is."""
    if n is None:
        n = _worker_torch_threads()
    if n is None:
        n = host_threads
    if n is None:
        return None
    try:
        import torch
    except ImportError:
        return n
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


def _worker_torch_threads() -> int | None:
    """Torch threads for a task on the Dask worker running it: the cores this
    process may use (CPU affinity, which the worker processes of a host or of a
    SLURM job share) divided by the task slots that share them, at least 1; None
    outside a Dask worker. The slots are the nthreads of every worker the
    scheduler lists on this worker's host, so several worker processes per host
    (`dask worker --nworkers 2`) and an in-process LocalCluster (every worker in
    one process, where torch's thread count is process-wide) split the cores
    instead of each taking them all; workers of other jobs on a shared node are
    counted too (fewer threads, never too many)."""
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):  # ValueError: not inside a Dask task
        return None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // _host_task_slots(worker))


def _host_task_slots(worker) -> int:
    """Task slots (nthreads) of the workers on `worker`'s host, from its
    scheduler; at least those of the workers in this process (the fallback when
    the scheduler does not answer within 10 s)."""
    from distributed import Worker
    from distributed.utils import sync

    in_process = sum(w.state.nthreads for w in list(Worker._instances) if w.status.name in ("running", "paused"))
    own = max(worker.state.nthreads, in_process)
    try:
        info = sync(worker.loop, worker.scheduler.identity, n_workers=-1, callback_timeout=10)["workers"]
    except Exception:  # noqa: BLE001 - a sizing hint: never fail the stage over it
        return own
    host = info.get(worker.address, {}).get("host")
    on_host = sum(int(w.get("nthreads", 0)) for w in info.values() if host is not None and w.get("host") == host)
    return max(own, on_host)


class _WorkerThreadTimeoutNotice(logging.Filter):
    """Drops Prefect's warning, on every stage task run in a Dask worker thread,
    that a timeout there cannot interrupt a blocking call: the stages' work is
    Python and numpy/torch loops, which the timeout does interrupt between two
    operations, and `runtime.stage_timeout_s` is a backstop against a hung stage,
    not a deadline to the second (docs/operations.md)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "but the task is running in a worker thread" not in record.getMessage()


logging.getLogger("prefect.task_runs").addFilter(_WorkerThreadTimeoutNotice())


def make_stage_task(name: str, retries: int = 1, timeout_seconds: float | None = None):
    """The Prefect task of stage `name` (see module docstring)."""
    entry = stage_entry(name)

    @task(
        name=name,
        task_run_name=f"{name}-{{sequence}}",
        cache_policy=StageCachePolicy(stage=name),
        persist_result=True,
        retries=retries,
        retry_delay_seconds=1,
        timeout_seconds=timeout_seconds,
    )
    def stage_task(store_root: str, sequence: str, upstream: dict[str, Any], cfg: dict,
                   mlflow: MlflowTarget | None = None, torch_threads: int | None = None,
                   device: str = "auto", host_threads: int | None = None) -> StageResult:
        logger = get_run_logger()
        _set_torch_threads(torch_threads, host_threads)  # None, None: sized to the Dask worker it runs on
        store = SequenceStore.at(store_root, sequence)  # sequence: its id <session>/<sequence>
        progress = MlflowProgress(mlflow, logger)
        refs = as_refs(name, upstream)
        # one prefix, growing steps, each summary once (StageProgress)
        stage_progress = StageProgress(Tee(progress, ProgressArtifact(progress_key(name, sequence),
                                                                      strip_prefix=name)), name)
        extra = {"device": None if device == "auto" else device} if entry.device else {}
        try:
            result = entry.run(store, **refs, cfg=stage_config(name, cfg), progress=stage_progress, **extra)
            if result.computed:
                progress.params(cfg, prefix=f"{name}.")
                for k, v in result.metrics.items():
                    stage_progress.metric(k, v)
            logger.info(f"{name} {sequence}: {'computed' if result.computed else 'up to date'} key={result.key[:12]}"
                        f" (pid {os.getpid()})")
            return result
        finally:
            progress.flush()

    return stage_task


STAGE_TASKS = {name: make_stage_task(name) for name in STAGES}
"""One task per registry entry (`egopressure.stages.registry.STAGES`), in pipeline order."""
