"""Code versions, derived: the source of every `egopressure` module that a
stage's module reaches through its imports (module-level and inside
functions, transitively: `import_closure`), hashed (`closure_hash`). Imports
are read from the source with `tokenize` (`scan_imports`), without importing
anything. `egopressure.stages.contract.StageDef.code_version` combines this with the
stage's explicit version."""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import io
import keyword
import re
import tokenize
from pathlib import Path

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
