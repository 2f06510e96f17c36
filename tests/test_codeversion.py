"""Derived code versions (egopressure.codeversion): the import closure of a
stage's module, the import scanner, and what an edit does to its key."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from egopressure.codeversion import PACKAGE_ROOT, closure_hash, import_closure, module_file
from egopressure.stages.registry import STAGES


def _package(root: Path, files: dict[str, str]) -> Path:
    pkg = root / "egopressure"
    for rel, text in files.items():
        p = pkg / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return pkg


def _fresh() -> None:
    """Forget the hashed sources (an appended comment changes no import, so the closures stay)."""
    closure_hash.cache_clear()


def test_closure_follows_function_level_relative_and_dynamic_imports(tmp_path):
    pkg = _package(tmp_path, {
        "__init__.py": "",
        "a.py": "def f():\n    from egopressure.sub import b\n",
        "sub/__init__.py": "",
        "sub/b.py": "from . import c\nfrom .d import thing\n",
        "sub/c.py": "import importlib\nM = importlib.import_module('egopressure.e')\n",
        "sub/d.py": "thing = 1\n",
        "e.py": "import numpy\n",
        "unrelated.py": "from egopressure import a\n",
    })
    assert import_closure("egopressure.a", root=pkg) == (
        "egopressure", "egopressure.a", "egopressure.e", "egopressure.sub", "egopressure.sub.b",
        "egopressure.sub.c", "egopressure.sub.d")
    with pytest.raises(ValueError, match="egopressure.nowhere"):
        import_closure("egopressure.nowhere", root=pkg)


@pytest.fixture(scope="module")
def package_copy(tmp_path_factory) -> Path:
    dst = tmp_path_factory.mktemp("pkg") / "egopressure"
    shutil.copytree(PACKAGE_ROOT, dst, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def _roots(name: str) -> tuple[str, ...]:
    return (STAGES[name].definition.code,)


@pytest.mark.parametrize("name", list(STAGES))
def test_an_edit_inside_a_stages_closure_changes_its_code_and_outside_does_not(name, package_copy):
    roots = _roots(name)
    inside = set(import_closure(*roots, root=package_copy))
    everything = {".".join(("egopressure", *p.relative_to(package_copy).with_suffix("").parts)).removesuffix(
        ".__init__") for p in package_copy.rglob("*.py")}
    outside = everything - inside
    assert outside, f"{name}: every module of the package is in its closure"
    before = closure_hash(roots, package_copy)
    for module in sorted(everything):
        path = module_file(module, package_copy)
        text = path.read_text()
        path.write_text(text + "\n# an edit\n")
        try:
            _fresh()
            changed = closure_hash(roots, package_copy) != before
        finally:
            path.write_text(text)
        assert changed == (module in inside), f"stage {name}: editing {module} {'did not change' if not changed else 'changed'} its code version"
    _fresh()


def test_the_modules_that_were_left_out_of_hand_kept_lists_are_in_the_closures():
    """The holes of the hand-kept lists: init's GrabCut refinement, the
    hand model under export's MANO fields."""
    assert "egopressure.init.mask_refine" in STAGES["init"].definition.modules
    assert "egopressure.hand.lbs" in STAGES["export"].definition.modules
    assert "egopressure.init.training.build" not in STAGES["init"].definition.modules  # training: the model files' sha256


# -- every file a stage executes lies inside its closure -------------------------------------------------------


@pytest.mark.slow
def test_every_file_a_stage_executes_lies_in_its_closure(sim_session_dir, tmp_path_factory):
    """Each stage of both tiny sequences (calibration and gesture), run at the
    quick preset under a tracer: the library files it executed are a subset
    of its import closure."""
    from stage_chain import processed_tiny

    chain = processed_tiny(sim_session_dir, tmp_path_factory)
    for name, files in chain.executed.items():
        allowed = {str(module_file(m)) for m in STAGES[name].definition.modules}
        assert files, f"stage {name} ran no library code"
        assert files <= allowed, f"stage {name} executed files outside its closure: {sorted(files - allowed)}"


def _ast_imports(source: str) -> list:
    """The reference for `scan_imports`: what `ast` says (main thread only)."""
    import ast

    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(0, a.name, ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append((node.level, node.module or "", tuple(a.name for a in node.names)))
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module", "__import__")):
            out.append((0, node.args[0].value.split(":")[0], ()))
    return sorted(out)


def test_the_import_scanner_agrees_with_ast_on_every_module_of_the_package():
    """Code versions read imports with `tokenize` (thread-safe, unlike CPython
    3.11's AST conversion): on every source file of the library, tasks, flows
    and deployments it finds exactly the imports `ast` finds."""
    from egopressure.codeversion import scan_imports

    files = [p for d in ("egopressure", "tasks", "flows", "deployments") for p in (PACKAGE_ROOT.parent / d).rglob("*.py")]
    assert len(files) > 100
    for f in files:
        text = f.read_text()
        assert sorted(scan_imports(text)) == _ast_imports(text), f


def test_the_import_scanner_on_tricky_statements():
    from egopressure.codeversion import scan_imports

    src = '''"""from egopressure.docstring import nothing"""
import a.b as c, d
if x: from .e import (f,
                      g as h)
def k():
    from ... import m; import n.o
    s = "import p"  # import q
    raise ValueError() from None
    yield from r
    importlib.import_module("egopressure.t:run")
    __import__(name)
from u import *
'''
    assert sorted(scan_imports(src)) == sorted([(0, "a.b", ()), (0, "d", ()), (1, "e", ("f", "g")), (3, "", ("m",)),
                                                (0, "n.o", ()), (0, "egopressure.t", ()), (0, "u", ("*",))])
    assert sorted(scan_imports(src)) == _ast_imports(src)
