"""The per-sequence stages in pipeline order: name, library entry point,
config section and upstream inputs. The orchestration layer (tasks/, flows/)
builds one task per entry; the library never imports it.

Adding a stage: write `run_<stage>(store, <upstream>..., cfg, progress)` in
its package, add its config section to `egopressure.config.PipelineConfig`
and one `StageEntry` here: `tasks/stages.py` makes its Prefect task and
`process_session` wires it from `upstream` (an upstream that is a stage the
sequence does not get, such as a gesture sequence's `calibration`, comes from
the participant and hand's calibration sequence; `raw` and `groundtruth` are
the raw sequence and the simulator's ground truth).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class StageEntry:
    """`run` is "module:function"; `upstream` names the keyword arguments that
    receive upstream references (StageRef or RawRef); `optional` those of them
    that may be None (pose without a β-calibration falls back to init's betas
    if its config allows). `device`: the function takes `device=` (a torch
    device; runtime config, never part of the stage key)."""

    name: str
    run: str
    section: str
    upstream: tuple[str, ...]
    stage_def: str
    optional: tuple[str, ...] = ()
    device: bool = False
    sequences: str = "all"
    """Which sequences get the stage: "all", "calibration" (β-calibration
    sequences only) or "annotated" (every other sequence)."""

    def applies_to(self, is_calibration: bool) -> bool:
        return self.sequences == "all" or (self.sequences == "calibration") == is_calibration

    def load(self) -> Callable:
        module, fn = self.run.split(":")
        return getattr(importlib.import_module(module), fn)

    def definition(self):
        module, attr = self.stage_def.split(":")
        return getattr(importlib.import_module(module), attr)


STAGES: dict[str, StageEntry] = {
    e.name: e
    for e in [
        StageEntry("ingest", "egopressure.io.ingest:run_ingest", "ingest", ("raw",), "egopressure.io.ingest:STAGE"),
        StageEntry("sync", "egopressure.sync.stage:run_sync", "sync", ("ingest",), "egopressure.sync.stage:STAGE"),
        StageEntry("tracking", "egopressure.tracking.stage:run_tracking", "tracking", ("ingest", "sync"),
                   "egopressure.tracking.stage:STAGE"),
        StageEntry("init", "egopressure.init.stage:run_init", "init", ("ingest", "sync"), "egopressure.init.stage:STAGE"),
        # per participant and hand, on its calibration sequence; the other sequences' pose depends on it
        StageEntry("calibration", "egopressure.fit.calibration:run_calibration", "calibration",
                   ("ingest", "sync", "init"), "egopressure.fit.calibration:STAGE", device=True, sequences="calibration"),
        StageEntry("pose", "egopressure.fit.pose_stage:run_pose", "pose",
                   ("ingest", "sync", "init", "calibration"), "egopressure.fit.pose_stage:STAGE",
                   optional=("calibration",), device=True, sequences="annotated"),
        StageEntry("shape", "egopressure.fit.shape_refinement:run_shape", "shape", ("ingest", "sync", "init", "pose"),
                   "egopressure.fit.shape_refinement:STAGE", device=True, sequences="annotated"),
        # groundtruth: the simulator's `<session>.groundtruth/<sequence>.h5` where there is one (errors vs truth)
        StageEntry("qa", "egopressure.qa.stage:run_qa", "qa", ("ingest", "sync", "init", "pose", "shape", "groundtruth"),
                   "egopressure.qa.stage:STAGE", optional=("groundtruth",), device=True, sequences="annotated"),
        StageEntry("export", "egopressure.io.release:run_export", "export",
                   ("ingest", "sync", "tracking", "shape", "init"), "egopressure.io.release:STAGE",
                   optional=("init",), sequences="annotated"),
    ]
}


def stages_for(is_calibration: bool) -> list[str]:
    """The stages a sequence gets, in pipeline order."""
    return [n for n, e in STAGES.items() if e.applies_to(is_calibration)]


def is_calibration_sequence(store) -> bool | None:
    """From the sequence.json its ingest recorded; None before ingest."""
    if not store.has("ingest"):
        return None
    from egopressure.io.ingest import IngestedSequence

    with IngestedSequence(store.stage_path("ingest")) as s:
        return bool(s.meta.is_calibration)


def stage(name: str) -> StageEntry:
    try:
        return STAGES[name]
    except KeyError:
        raise KeyError(f"unknown stage {name!r}; stages: {', '.join(STAGES)}") from None
