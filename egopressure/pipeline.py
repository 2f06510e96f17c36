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
functions, transitively: `import_closure`), plus an explicit version string
(and, for init, the sha256 of its model files). So a config change re-runs
that stage and everything downstream, and nothing upstream; an edit of any
library file a stage can run re-runs it too (Prefect's TASK_SOURCE would not
see that), and an edit of a file it cannot reach does not. Each `StageDef.run` first looks the key up in the store, so calling a
stage whose output is current costs one attribute read.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.util
import io
import keyword
import re
import tokenize
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from egopressure.configbase import ConfigBase, canonical_json, content_hash
from egopressure.io.store import SequenceStore, StageWriter, StoreError, read_stage_info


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


PACKAGE = "egopressure"
PACKAGE_ROOT = Path(__file__).resolve().parent
"""The library's folder; code versions cover the modules below it."""


def module_file(module: str, root: Path = PACKAGE_ROOT) -> Path | None:
    """The source file of `egopressure` module `module` (a package: its
    `__init__.py`), or None if there is no such module. Found by path, not
    by importing it."""
    parts = module.split(".")
    if parts[0] != PACKAGE:
        return None
    p = root.joinpath(*parts[1:])
    if (p / "__init__.py").is_file():
        return p / "__init__.py"
    if p.with_suffix(".py").is_file():
        return p.with_suffix(".py")
    return None


def _direct_imports(module: str, root: Path) -> set[str]:
    """The `egopressure` modules that `module`'s source imports anywhere in
    the file (module level, functions, conditionals), with the packages that
    importing them executes (`a.b.c` runs `a/__init__` and `a/b/__init__`).
    `from pkg import name` counts `pkg.name` when that is a module."""
    path = module_file(module, root)
    is_pkg = path.name == "__init__.py"
    try:
        statements = scan_imports(path.read_text())
    except (tokenize.TokenError, SyntaxError) as exc:
        raise ValueError(f"code version: cannot read the imports of {path}: {exc}") from exc
    named: set[str] = set()
    for level, mod, names in statements:
        if level:  # relative: resolve against this module's package
            base = module.split(".") if is_pkg else module.split(".")[:-1]
            base = base[:len(base) - (level - 1)]
            mod = ".".join(base + ([mod] if mod else []))
        named.add(mod)
        named.update(f"{mod}.{n}" for n in names)
    out: set[str] = set()
    for name in named:
        parts = name.split(".")
        for i in range(1, len(parts) + 1):
            prefix = ".".join(parts[:i])
            if module_file(prefix, root) is not None:
                out.add(prefix)
    return out


_SKIP = (tokenize.COMMENT, tokenize.NL, tokenize.ENCODING)
_STATEMENT_START = (tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT)


def scan_imports(source: str) -> list[tuple[int, str, tuple[str, ...]]]:
    """Every import in `source`, anywhere (module level, functions, branches):
    (level, module, names) per statement, as `ast.ImportFrom` would give them
    (`import a.b` is (0, "a.b", ()); `from ..x import y, z` is (2, "x", ("y", "z"))),
    and `import_module("m")` / `__import__("m")` calls with a literal name as
    (0, "m", ()).

    Read with `tokenize`, not `ast`: CPython 3.11's AST conversion keeps its
    recursion depth in state that all threads share (CPython gh-106905), and
    stage tasks computing their keys in the threads of one Dask worker failed
    with "SystemError: AST constructor recursion depth mismatch" even with
    the platform's own parses serialised (other libraries parse too)."""
    toks = [t for t in tokenize.generate_tokens(io.StringIO(source).readline) if t.type not in _SKIP]
    out: list[tuple[int, str, tuple[str, ...]]] = []
    n = len(toks)

    def dotted(i: int) -> tuple[str, int]:
        parts = []
        while i < n and toks[i].type == tokenize.NAME and not keyword.iskeyword(toks[i].string):
            parts.append(toks[i].string)
            if i + 1 < n and toks[i + 1].string == ".":
                i += 2
            else:
                i += 1
                break
        return ".".join(parts), i

    def end(i: int) -> bool:
        return i >= n or toks[i].type in (tokenize.NEWLINE, tokenize.ENDMARKER) or toks[i].string == ";"

    for k, t in enumerate(toks):
        start = k == 0 or toks[k - 1].type in _STATEMENT_START or toks[k - 1].string in (";", ":")
        if t.type == tokenize.NAME and t.string == "import" and start:
            i = k + 1
            while not end(i):
                name, i = dotted(i)
                out.append((0, name, ()))
                if i < n and toks[i].string == "as":
                    i += 2
                if i < n and toks[i].string == ",":
                    i += 1
                elif not end(i):
                    break
        elif t.type == tokenize.NAME and t.string == "from" and start:
            i, level = k + 1, 0
            while i < n and toks[i].string in (".", "..."):
                level += len(toks[i].string)
                i += 1
            mod, i = dotted(i)
            if i >= n or toks[i].string != "import":
                continue
            i += 1
            names = []
            while not end(i) and toks[i].string != ")":
                if toks[i].string in ("(", ","):
                    i += 1
                    continue
                if toks[i].type == tokenize.NAME or toks[i].string == "*":
                    names.append(toks[i].string)
                    i += 3 if i + 1 < n and toks[i + 1].string == "as" else 1
                else:
                    break
            out.append((level, mod, tuple(names)))
        elif (t.type == tokenize.NAME and t.string in ("import_module", "__import__") and k + 2 < n
              and toks[k + 1].string == "(" and toks[k + 2].type == tokenize.STRING):
            literal = _PLAIN_STRING.fullmatch(toks[k + 2].string)
            if literal:
                out.append((0, literal.group(2).split(":")[0], ()))
    return out


_PLAIN_STRING = re.compile(r"""[rRuU]?(['"])([\w.:]*)\1""")
"""A string literal that can name a module (no escapes, no f-string)."""


def import_closure(*modules: str, root: Path = PACKAGE_ROOT) -> tuple[str, ...]:
    """Every `egopressure` module that `modules` reach through imports,
    transitively, themselves included, sorted. Over-inclusive by design (an
    import inside a branch that never runs still counts): a stage may re-run
    after an edit it would not have seen, never the reverse."""
    return _closure(tuple(sorted(modules)), root)


@functools.lru_cache(maxsize=None)
def _closure(modules: tuple[str, ...], root: Path) -> tuple[str, ...]:
    seen: set[str] = set()
    todo = list(modules)
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        if module_file(m, root) is None:
            raise ValueError(f"code version: module {m!r} not found under {root}")
        seen.add(m)
        todo.extend(_direct_imports(m, root) - seen)
    return tuple(sorted(seen))


@functools.lru_cache(maxsize=None)
def closure_hash(modules: tuple[str, ...], root: Path = PACKAGE_ROOT) -> str:
    """Hash of the source of every module in `import_closure(*modules)`.
    Read once per process, as the modules are: a running service keys its
    outputs by the code it runs, not by files edited since it started."""
    h = hashlib.blake2b(digest_size=16)
    for m in import_closure(*modules, root=root):
        h.update(m.encode() + b"\0")
        h.update(module_file(m, root).read_bytes())
    return h.hexdigest()


@dataclass(frozen=True)
class StageDef:
    """A stage's identity: its name, the module that runs it (`code`: the
    adapter's module, `__name__` where the stage is declared; its import
    closure is the stage's code), and an explicit version string to bump on
    behaviour changes that live outside the code (an external tool)."""

    name: str
    code: str | tuple[str, ...]
    version: str = "1"

    @property
    def modules(self) -> tuple[str, ...]:
        """Every `egopressure` module the stage can run (`import_closure`)."""
        return import_closure(*((self.code,) if isinstance(self.code, str) else self.code))

    @property
    def code_version(self) -> str:
        roots = (self.code,) if isinstance(self.code, str) else self.code
        return content_hash(f"{self.version}|{closure_hash(tuple(roots))}")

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
        temporary file and the writer's metrics; it runs at most once per key:
        one writer per (sequence, stage) at a time (`writer_lock`), and a run
        that waited for another writer of the same key takes its output.
        Before computing, every upstream stage file must still carry the key
        this run was handed (`check_upstream`)."""
        key = self.key(list(upstream.values()), config)
        ref = StageRef(store.sequence, self.name, key, str(store.stage_path(self.name)))
        if store.has(self.name, key):
            return _published(ref, store)
        with store.writer_lock(self.name):
            if store.has(self.name, key):  # computed by the writer this run waited for
                return _published(ref, store)
            check_upstream(self.name, upstream)
            cfg_json = config.model_dump(mode="json") if config is not None else {}
            with store.publish(self.name, key, cfg_json, self.code_version,
                               {name: u.key for name, u in upstream.items()}, clean=True) as out:
                compute(out)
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


def load_stage_def(module: str, attr: str = "STAGE") -> StageDef:
    """Import `module` and return its `StageDef` (for registries)."""
    return getattr(importlib.import_module(module), attr)
