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

import os
import uuid
from dataclasses import dataclass
from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import CachePolicy

from egopressure.config import PipelineConfig
from egopressure.configbase import content_hash
from egopressure.io.store import SequenceStore
from egopressure.stages.contract import RawRef, StageRef, StageResult
from egopressure.stages.registry import STAGES
from egopressure.stages.registry import stage as stage_entry
from tasks.mlflow_records import MlflowProgress, MlflowTarget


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


def _set_torch_threads(n: int | None) -> None:
    if n is None:
        return
    try:
        import torch
    except ImportError:
        return
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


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
                   device: str = "auto") -> StageResult:
        logger = get_run_logger()
        _set_torch_threads(torch_threads)
        store = SequenceStore.at(store_root, sequence)  # sequence: its id <session>/<sequence>
        progress = MlflowProgress(mlflow, logger)
        refs = as_refs(name, upstream)
        extra = {"device": None if device == "auto" else device} if entry.device else {}
        try:
            result = entry.run(store, **refs, cfg=stage_config(name, cfg), progress=progress.child(name), **extra)
            if result.computed:
                progress.params(cfg, prefix=f"{name}.")
                for k, v in result.metrics.items():
                    progress.metric(f"{name}/{k}", v)
            logger.info(f"{name} {sequence}: {'computed' if result.computed else 'up to date'} key={result.key[:12]}"
                        f" (pid {os.getpid()})")
            return result
        finally:
            progress.flush()

    return stage_task


STAGE_TASKS = {name: make_stage_task(name) for name in STAGES}
"""One task per registry entry (`egopressure.stages.registry.STAGES`), in pipeline order."""
