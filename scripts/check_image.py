"""Check that an installed EgoPressure environment (the image, or a venv) has
what the services run: torch and torchvision at the project's pins, the
built-in ONNX models intact inside the installed package, the init stage's
default model files resolved there, the orchestration packages and MLflow's
PostgreSQL driver importable, and the `egopressure` command on PATH.

    python scripts/check_image.py --torch 2.14.1 --torchvision 0.29.1 [--skip-import psycopg2]

infra/Dockerfile runs it as its last build step, so an image without its
models or with another torch never gets built. Prints one JSON line on
success; exits 1 with one line per problem otherwise.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import importlib.metadata
import json
import shutil
import sys
from pathlib import Path

RUNTIME_IMPORTS = ("prefect", "prefect_dask", "dask", "distributed", "mlflow", "psycopg2", "onnxruntime", "cv2")
"""Modules a service imports at start-up (psycopg2: MLflow's PostgreSQL backend store)."""


def check_pin(dist: str, version: str) -> list[str]:
    """`dist` is installed at `version` (its local label, `+cpu` / `+cu130`, ignored)."""
    try:
        got = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return [f"{dist}: not installed (the pin is {dist}=={version})"]
    return [] if got.split("+", 1)[0] == version else [f"{dist}: {got} installed, the pin is {dist}=={version}"]


def check_models(models_dir: Path) -> list[str]:
    """Every file `models_dir/manifest.json` lists is there with the manifest's bytes and sha256."""
    manifest = models_dir / "manifest.json"
    try:
        files = json.loads(manifest.read_text())["files"]
    except (OSError, KeyError, json.JSONDecodeError) as e:
        return [f"{manifest}: unreadable models manifest ({e})"]
    problems = []
    for name, spec in sorted(files.items()):
        path = models_dir / name
        if not path.is_file():
            problems.append(f"{path}: built-in model missing")
            continue
        data = path.read_bytes()
        if len(data) != spec["bytes"] or hashlib.sha256(data).hexdigest() != spec["sha256"]:
            problems.append(f"{path}: differs from {manifest} ({len(data)} bytes, the manifest says {spec['bytes']})")
    return problems


def check_init_defaults() -> list[str]:
    """The init stage's default config resolves to model files that exist."""
    from egopressure.init.config import InitConfig, resolved_models

    return [f"init default model {role}: {path} does not exist"
            for role, path in resolved_models(InitConfig()).items() if not Path(path).is_file()]


def check_imports(modules: tuple[str, ...] = RUNTIME_IMPORTS) -> list[str]:
    problems = []
    for mod in modules:
        try:
            importlib.import_module(mod)
        except Exception as e:  # noqa: BLE001 - any import failure is a broken image
            problems.append(f"import {mod}: {type(e).__name__}: {e}")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--torch", required=True, help="torch's pinned version, e.g. 2.14.1")
    ap.add_argument("--torchvision", required=True, help="torchvision's pinned version, e.g. 0.29.1")
    ap.add_argument("--skip-import", action="append", default=[], metavar="MODULE",
                    help="do not require this module of RUNTIME_IMPORTS (a venv without the image's extras)")
    args = ap.parse_args(argv)
    unknown = set(args.skip_import) - set(RUNTIME_IMPORTS)
    if unknown:
        ap.error(f"--skip-import {', '.join(sorted(unknown))}: not one of {', '.join(RUNTIME_IMPORTS)}")
    problems = check_pin("torch", args.torch) + check_pin("torchvision", args.torchvision)
    try:
        import egopressure
    except ImportError as e:
        problems.append(f"import egopressure: {e}")
        models_dir = None
    else:
        models_dir = Path(egopressure.__file__).resolve().parent / "models"
        problems += check_models(models_dir) + check_init_defaults()
    problems += check_imports(tuple(m for m in RUNTIME_IMPORTS if m not in args.skip_import))
    if shutil.which("egopressure") is None:
        problems.append("the `egopressure` command is not on PATH")
    if problems:
        print("\n".join(f"check_image: {p}" for p in problems), file=sys.stderr)
        return 1
    print(json.dumps({"torch": importlib.metadata.version("torch"),
                      "torchvision": importlib.metadata.version("torchvision"), "models": str(models_dir)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
