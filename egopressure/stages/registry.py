"""The registry: the per-sequence stages in pipeline order, each with its
run function and definition (the adapter's `run_<stage>` and `STAGE`), its
config section and its upstream inputs. The orchestration layer (tasks/,
flows/) generates one Prefect task per entry and the flow's wiring from the
`upstream` declarations; the library never imports the orchestration.

Adding a stage: write its adapter `egopressure/stages/<stage>.py` (a
`STAGE = StageDef(...)` and `run_<stage>(store, <upstream>..., cfg,
progress)`), add its config section to `egopressure.config.PipelineConfig`
and one `StageEntry` here. An upstream that is a stage the sequence does not
get, such as a gesture sequence's `calibration`, comes from the participant
and hand's calibration sequence; `raw` and `groundtruth` are the raw
sequence and the simulator's ground truth.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from egopressure.stages import calibration, export, ingest, init, pose, qa, shape, sync, tracking
from egopressure.stages.contract import StageDef, StageResult


@dataclass(frozen=True)
class StageEntry:
    """`run`: the adapter's run function; `definition`: its StageDef;
    `upstream` names the keyword arguments of `run` that receive upstream
    references (StageRef or RawRef); `optional` those of them that may be
    None (pose without a β-calibration falls back to init's betas if its
    config allows). `device`: `run` takes `device=` (a torch device; runtime
    config, never part of the stage key)."""

    run: Callable[..., StageResult]
    definition: StageDef
    section: str
    upstream: tuple[str, ...]
    optional: tuple[str, ...] = ()
    device: bool = False
    sequences: str = "all"
    """Which sequences get the stage: "all", "calibration" (β-calibration
    sequences only) or "annotated" (every other sequence)."""

    @property
    def name(self) -> str:
        return self.definition.name

    def applies_to(self, is_calibration: bool) -> bool:
        return self.sequences == "all" or (self.sequences == "calibration") == is_calibration


STAGES: dict[str, StageEntry] = {
    e.name: e
    for e in [
        StageEntry(ingest.run_ingest, ingest.STAGE, "ingest", ("raw",)),
        StageEntry(sync.run_sync, sync.STAGE, "sync", ("ingest",)),
        StageEntry(tracking.run_tracking, tracking.STAGE, "tracking", ("ingest", "sync")),
        StageEntry(init.run_init, init.STAGE, "init", ("ingest", "sync")),
        # per participant and hand, on its calibration sequence; the other sequences' pose depends on it
        StageEntry(calibration.run_calibration, calibration.STAGE, "calibration", ("ingest", "sync", "init"),
                   device=True, sequences="calibration"),
        StageEntry(pose.run_pose, pose.STAGE, "pose", ("ingest", "sync", "init", "calibration"),
                   optional=("calibration",), device=True, sequences="annotated"),
        StageEntry(shape.run_shape, shape.STAGE, "shape", ("ingest", "sync", "init", "pose"), device=True,
                   sequences="annotated"),
        # groundtruth: the simulator's `<session>.groundtruth/<sequence>.h5` where there is one (errors vs truth)
        StageEntry(qa.run_qa, qa.STAGE, "qa", ("ingest", "sync", "init", "pose", "shape", "groundtruth"),
                   optional=("groundtruth",), device=True, sequences="annotated"),
        StageEntry(export.run_export, export.STAGE, "export", ("ingest", "sync", "tracking", "shape", "init"),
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
