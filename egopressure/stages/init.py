"""The `init` stage: automatic hand pose initialization of one sequence in the
store (the algorithm: `egopressure.init.initializer`; its config and model
files: `egopressure.init.config`).

The stage's code version includes the sha256 of every model file the config
resolves to (`StageDef.files` = `resolved_models`): pointing the config at
other ONNX files, or replacing a file in place, re-runs init and everything
after it.
"""

from __future__ import annotations

from egopressure.init.config import InitConfig, resolved_models
from egopressure.init.initializer import FLAG_FEW_VIEWS, FLAG_SKIPPED, Initializer
from egopressure.io.store import SequenceStore, StageWriter
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.stages.contract import StageDef, StageRef, StageResult, Upstream


STAGE = StageDef("init", code=__name__, version="1", files=resolved_models)
"""The init stage; its code version includes the default models' sha256 (the training code,
`egopressure.init.training.build`, lies outside the stage's import closure: the model files stand for it)."""


# -- the stage ---------------------------------------------------------------------------


def run_init(store: SequenceStore, ingest: StageRef, sync: StageRef, cfg: InitConfig,
             progress: Progress = NULL_PROGRESS) -> StageResult:
    """Run (or find up to date) the init stage of one sequence (module docstring;
    layout in docs/store-layout.md, `init`)."""
    upstream: dict[str, Upstream] = {"ingest": ingest, "sync": sync}

    def compute(out: StageWriter) -> None:
        from egopressure.io.frames import SequenceFrames

        with SequenceFrames(ingest, sync) as frames:
            Initializer(cfg).run(frames, out, progress)

    return STAGE.run(store, upstream, cfg, compute)


__all__ = ["FLAG_FEW_VIEWS", "FLAG_SKIPPED", "InitConfig", "Initializer", "STAGE", "resolved_models", "run_init"]
