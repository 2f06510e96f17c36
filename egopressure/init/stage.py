"""The `init` stage: automatic hand pose initialization of one sequence in the
store (the algorithm: `egopressure.init.initializer`; its config and model
files: `egopressure.init.config`).

The stage key includes the sha256 of every model file the config resolves to
(`InitStageDef`): pointing the config at other ONNX files, or replacing a
file in place, re-runs init and everything after it.
"""

from __future__ import annotations

from dataclasses import dataclass

from egopressure.init.config import InitConfig, file_digest, models_digest, resolved_models
from egopressure.init.initializer import FLAG_FEW_VIEWS, FLAG_SKIPPED, Initializer
from egopressure.io.store import SequenceStore, StageWriter
from egopressure.pipeline import StageDef, StageRef, StageResult, Upstream
from egopressure.progress import NULL_PROGRESS, Progress


@dataclass(frozen=True)
class InitStageDef(StageDef):
    """A StageDef whose code version also hashes the model files of the config
    it runs with (so a different ONNX file gives a different stage key)."""

    def for_config(self, config: InitConfig | None) -> StageDef:
        """The plain StageDef for `config`: version = base version + models digest."""
        return StageDef(self.name, self.code, f"{self.version}+models:{models_digest(config)}")

    @property
    def code_version(self) -> str:
        return self.for_config(None).code_version

    def key(self, upstream, config) -> str:
        return self.for_config(config).key(upstream, config)

    def run(self, store, upstream, config, compute) -> StageResult:
        return self.for_config(config).run(store, upstream, config, compute)


STAGE = InitStageDef("init", code=__name__, version="1")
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


__all__ = ["FLAG_FEW_VIEWS", "FLAG_SKIPPED", "InitConfig", "InitStageDef", "Initializer", "STAGE", "file_digest",
           "models_digest", "resolved_models", "run_init"]
