"""The per-sequence stages in pipeline order: name, library entry point,
config section and upstream inputs. The orchestration layer (tasks/, flows/)
builds one task per entry; the library never imports it.

Adding a stage: write `run_<stage>(store, <upstream>..., cfg, progress)` in
its package, add its config section to `egopressure.config.PipelineConfig`,
add one `StageEntry` here, one task in `tasks/stages.py` and one line in the
flow.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class StageEntry:
    """`run` is "module:function"; `upstream` names the keyword arguments that
    receive upstream references (StageRef or RawRef)."""

    name: str
    run: str
    section: str
    upstream: tuple[str, ...]
    stage_def: str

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
    ]
}


def stage(name: str) -> StageEntry:
    try:
        return STAGES[name]
    except KeyError:
        raise KeyError(f"unknown stage {name!r}; stages: {', '.join(STAGES)}") from None
