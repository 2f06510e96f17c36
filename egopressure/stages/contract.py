"""The stage contract: stage references, results, keys and code versions.

A stage is a function `run_<stage>(store, upstream refs, cfg) -> StageResult`
in `egopressure/`. It reads its inputs from the store, writes its outputs
under its own file (published atomically, see `egopressure.io.store`) and
returns a small result: the output reference with its content key, and
summary metrics. Large arrays never leave the store.

The stage key hashes the upstream stage keys, the stage's own config
(canonical JSON) and the stage's code version. The code version is derived,
never listed by hand: the source of every `egopressure` module that the
stage's module reaches through its imports (module-level and inside
functions, transitively: `egopressure.codeversion`), plus an explicit
version string and the sha256 of the files it loads (`StageDef.files`: init's
model files, the hand model's MANO files). So a config
change re-runs that stage and everything downstream, and nothing upstream;
an edit of any library file a stage can run re-runs it too (Prefect's
TASK_SOURCE would not see that), and an edit of a file it cannot reach does
not. Each `StageDef.run` first looks the key up in the store, so calling a
stage whose output is current costs one attribute read.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egopressure.assets import file_digest
from egopressure.codeversion import closure_hash, import_closure
from egopressure.configbase import ConfigBase, canonical_json, content_hash
from egopressure.io.store import SequenceStore, StageWriter, StoreError, read_stage_info, sequence_id


@dataclass(frozen=True)
class StageRef:
    """Where a stage's output lives and what it is: `path` is the stage file,
    `key` its stage key (a content key: equal keys, equal outputs);
    `sequence` the bare sequence name, `session` its session ("" for a store
    outside a workspace)."""

    sequence: str
    stage: str
    key: str
    path: str
    session: str = ""

    @classmethod
    def of(cls, store: SequenceStore, stage: str, key: str | None = None) -> "StageRef":
        """The reference of `stage` in `store`: with `key`, or the published output's."""
        return cls(store.sequence, stage, store.info(stage).key if key is None else key,
                   str(store.stage_path(stage)), store.session)

    @property
    def id(self) -> str:
        """`<session>/<sequence>` (see `egopressure.io.store.sequence_id`)."""
        return sequence_id(self.session, self.sequence)

    @property
    def store(self) -> SequenceStore:
        """The sequence store that holds this output."""
        seq_dir = Path(self.path).parent
        root = seq_dir.parent.parent if self.session else seq_dir.parent
        return SequenceStore(root, self.sequence, self.session)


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


@dataclass(frozen=True)
class StageDef:
    """A stage's identity: its name, the module that runs it (`code`: the
    adapter's module, `__name__` where the stage is declared; its import
    closure is the stage's code), an explicit version string to bump on
    behaviour changes that live outside the code (an external tool), and
    `files`: the files the stage loads for a config (model weights, a MANO
    hand), by role, whose sha256 is part of its code version."""

    name: str
    code: str
    version: str = "1"
    files: Callable[[Any], Mapping[str, Path]] | None = None

    @property
    def modules(self) -> tuple[str, ...]:
        """Every `egopressure` module the stage can run (`import_closure`)."""
        return import_closure(self.code)

    def code_version(self, config: ConfigBase | None = None) -> str:
        """The stage's code version when it runs `config` (None: the defaults):
        its import closure's source, `version`, and the sha256 of its `files`."""
        code = f"{self.version}|{closure_hash((self.code,))}"
        if self.files is not None:
            files = self.files(config)
            code += "|" + "|".join(f"{role}={file_digest(p)}" for role, p in sorted(files.items()))
        return content_hash(code)

    def key(self, upstream: Sequence[Upstream], config: ConfigBase | Mapping | None) -> str:
        cfg = config if isinstance(config, ConfigBase) else None
        return stage_key(self.name, [u.key for u in upstream], config, self.code_version(cfg))

    def run(
        self,
        store: SequenceStore,
        upstream: Mapping[str, Upstream],
        config: ConfigBase | None,
        compute: Callable[[StageWriter], None],
    ) -> StageResult:
        """Return the stage's current output, computing and publishing it if
        the store has none with this key. `compute(writer)` fills the
        temporary file and the writer's metrics; it runs at most once per key:
        one writer per (session, sequence, stage) at a time (`writer_lock`), and a run
        that waited for another writer of the same key takes its output.
        Before computing, and again before publishing, every upstream stage
        file must still carry the key this run was handed (`check_upstream`):
        a concurrent run with another config that replaced one meanwhile
        makes this one fail, publishing nothing, rather than mix the two."""
        key = self.key(list(upstream.values()), config)
        ref = StageRef.of(store, self.name, key)
        if store.has(self.name, key):
            return _published(ref, store)
        with store.writer_lock(self.name):
            if store.has(self.name, key):  # computed by the writer this run waited for
                return _published(ref, store)
            check_upstream(self.name, upstream)
            cfg_json = config.model_dump(mode="json") if config is not None else {}
            raw = {name: {"kind": u.kind, "path": u.path, "key": u.key, "sequence": u.sequence}
                   for name, u in upstream.items() if isinstance(u, RawRef)}
            with store.publish(self.name, key, cfg_json, self.code_version(config),
                               {name: u.key for name, u in upstream.items()}, clean=True, inputs=raw) as out:
                compute(out)
                check_upstream(self.name, upstream)  # and still, before it publishes: none replaced meanwhile
                metrics, summary = dict(out.metrics), dict(out.summary)
        return StageResult(ref, metrics, summary, computed=True)


def _published(ref: StageRef, store: SequenceStore) -> StageResult:
    info = store.info(ref.stage)
    return StageResult(ref, info.metrics, info.summary, computed=False)


def check_upstream(stage: str, upstream: Mapping[str, Upstream]) -> None:
    """Raise `StoreError` unless every upstream stage file still carries the
    key its reference was handed with (another run may have replaced it with
    another config's output since, or removed it)."""
    for name, u in upstream.items():
        if not isinstance(u, StageRef):
            continue
        info = read_stage_info(u.path)
        if info is not None and info.key == u.key:
            continue
        found = f"key {info.key[:12]}" if info is not None else "no complete output"
        raise StoreError(f"stage {stage}: upstream {name!r} ({u.path}) now holds {found}, not the key "
                         f"{u.key[:12]} this run was handed: another run replaced it; run again")
