"""The stage contract: stage references, results, keys and code versions.

A stage is a function `run_<stage>(store, upstream refs, cfg) -> StageResult`
in `egopressure/`. It reads its inputs from the store, writes its outputs
under its own file (published atomically, see `egopressure.io.store`) and
returns a small result: the output reference with its content key, and
summary metrics. Large arrays never leave the store.

The stage key hashes the upstream stage keys, the stage's own config
(canonical JSON) and the stage's code version: the source of the library
modules it runs plus an explicit version string. So a config change re-runs
that stage and everything downstream, and nothing upstream; an edit of the
library code a stage calls re-runs it too (Prefect's TASK_SOURCE would not see
that). Each `StageDef.run` first looks the key up in the store, so calling a
stage whose output is current costs one attribute read.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.util
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egopressure.configbase import ConfigBase, canonical_json, content_hash
from egopressure.io.store import SequenceStore, StageWriter


@dataclass(frozen=True)
class StageRef:
    """Where a stage's output lives and what it is: `path` is the stage file,
    `key` its stage key (a content key: equal keys, equal outputs)."""

    sequence: str
    stage: str
    key: str
    path: str

    @property
    def store(self) -> SequenceStore:
        """The sequence store that holds this output."""
        p = Path(self.path)
        return SequenceStore(p.parent.parent, p.parent.name)


@dataclass(frozen=True)
class RawRef:
    """An input that is not a stage output (a raw sequence folder, a release
    slice): `key` is a hash of its content, not of its path or mtime."""

    kind: str
    path: str
    key: str
    sequence: str


@dataclass(frozen=True)
class StageResult:
    """What a stage returns: its reference, summary metrics, small extras, and
    whether it was computed now (False: an up-to-date output was found)."""

    ref: StageRef
    metrics: dict[str, float] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    computed: bool = True

    @property
    def key(self) -> str:
        return self.ref.key


Upstream = StageRef | RawRef


def stage_key(stage: str, upstream_keys: Sequence[str], config: ConfigBase | Mapping | None, code_version: str) -> str:
    """The content key of a stage's output (32 hex characters)."""
    if isinstance(config, ConfigBase):
        cfg = config.model_dump(mode="json")
    else:
        cfg = dict(config or {})
    payload = {"stage": stage, "upstream": list(upstream_keys), "config": cfg, "code": code_version}
    return content_hash(canonical_json(payload))


@functools.lru_cache(maxsize=None)
def source_hash(module: str) -> str:
    """Hash of the source of `module` (for a package: every .py file under it)."""
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise ValueError(f"code version: module {module!r} not found")
    origin = Path(spec.origin)
    files = sorted(origin.parent.rglob("*.py")) if origin.name == "__init__.py" else [origin]
    h = hashlib.blake2b(digest_size=16)
    for f in files:
        h.update(f.relative_to(origin.parent).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


@dataclass(frozen=True)
class StageDef:
    """A stage's identity: its name, the library modules whose source is its
    code version, and an explicit version string to bump on behaviour changes
    that live elsewhere (a model file, an external tool)."""

    name: str
    code: tuple[str, ...]
    version: str = "1"

    @property
    def code_version(self) -> str:
        parts = [self.version] + [f"{m}:{source_hash(m)}" for m in sorted(self.code)]
        return content_hash("|".join(parts))

    def key(self, upstream: Sequence[Upstream], config: ConfigBase | Mapping | None) -> str:
        return stage_key(self.name, [u.key for u in upstream], config, self.code_version)

    def run(
        self,
        store: SequenceStore,
        upstream: Mapping[str, Upstream],
        config: ConfigBase | None,
        compute: Callable[[StageWriter], None],
    ) -> StageResult:
        """Return the stage's current output, computing and publishing it if
        the store has none with this key. `compute(writer)` fills the
        temporary file and the writer's metrics; it runs at most once."""
        key = self.key(list(upstream.values()), config)
        ref = StageRef(store.sequence, self.name, key, str(store.stage_path(self.name)))
        if store.has(self.name, key):
            info = store.info(self.name)
            return StageResult(ref, info.metrics, info.summary, computed=False)
        cfg_json = config.model_dump(mode="json") if config is not None else {}
        with store.publish(self.name, key, cfg_json, self.code_version,
                           {name: u.key for name, u in upstream.items()}) as out:
            compute(out)
            metrics, summary = dict(out.metrics), dict(out.summary)
        return StageResult(ref, metrics, summary, computed=True)


def load_stage_def(module: str, attr: str = "STAGE") -> StageDef:
    """Import `module` and return its `StageDef` (for registries)."""
    return getattr(importlib.import_module(module), attr)
