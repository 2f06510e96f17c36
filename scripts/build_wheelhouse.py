"""`make wheelhouse`: every wheel the project's image installs, in one folder,
with a lock file, so that `infra/Dockerfile` builds with no network.

    python scripts/build_wheelhouse.py [OUT] [--torch-index URL] [--subset REQ ...]

Run it on a Linux x86_64 machine that reaches the package registry (pip
evaluates dependency markers on the machine it runs on); carry OUT (default
`wheelhouse/`, git-ignored) to the lab server (docs/operations.md, "On a lab
server"). What it does, in a fresh staging folder that replaces OUT only when
every check passed:

1. builds the project's own wheel from the checkout's files (tracked and
   untracked but not ignored: no stale `build/` goes in) with
   `pip wheel --no-deps`;
2. `pip download --only-binary=:all:` for the image's platform (CPython 3.11,
   glibc 2.36 x86_64: `python:3.11-slim-bookworm`) of the project wheel with
   the `orchestration` extra, the image's extra packages (`IMAGE_EXTRAS`), the
   pinned torch / torchvision (`TORCH_PINS`, the Makefile's) and the build
   backend of pyproject.toml (the image builds the project from its own
   tree), all under a constraints file that allows no other torch or
   torchvision than the pinned ones. With `--torch-index` (e.g. PyTorch's CPU
   index) torch and torchvision come from that index alone, first, and their
   exact builds (`2.14.1+cpu`) become the constraints;
3. checks: exactly one torch and one torchvision wheel, at the pins; the
   project wheel carries every built-in model of `egopressure/models/manifest.json`
   with its size and sha256;
4. writes OUT/requirements.lock: every third-party wheel as
   `name==version --hash=sha256:...` (for `pip install --no-index
   --require-hashes`), the project's wheel named in a comment (it is installed
   on its own, `--no-deps`, or built from the tree by the Dockerfile).

`--subset REQ` (repeatable) resolves only those requirements (plus the project
wheel, with `--no-deps`): a quick check of the logic; the lock says SUBSET and
the pins check applies to the torch wheels only if they were asked for.
Nothing here imports the project: the script needs only Python 3.11 and pip.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TORCH_PINS = {"torch": "2.14.1", "torchvision": "0.29.1"}
"""The torch build the project runs (the Makefile installs the same; pyproject.toml deliberately omits it)."""
IMAGE_EXTRAS = ("psycopg2-binary==2.9.13",)
"""What the image installs beyond the project with its `orchestration` extra: MLflow's PostgreSQL driver."""
EXTRA = "orchestration"
PYTHON_VERSION = "3.11"
GLIBC = (2, 36)
"""The image's glibc (Debian bookworm): wheels tagged manylinux_2_x for x <= 36 run there."""
ARCH = "x86_64"
LOCK_NAME = "requirements.lock"
MANIFEST = Path("egopressure") / "models" / "manifest.json"


class WheelhouseError(RuntimeError):
    """A wheelhouse that must not be used; the message says which file or pin is wrong."""


@dataclass(frozen=True)
class Wheel:
    """One wheel file: its distribution name (normalised), version and path."""

    name: str
    version: str
    path: Path

    @classmethod
    def parse(cls, path: Path) -> Wheel:
        parts = path.name[: -len(".whl")].split("-")
        if not path.name.endswith(".whl") or len(parts) not in (5, 6):
            raise WheelhouseError(f"{path}: not a wheel file name (name-version-[build-]python-abi-platform.whl)")
        return cls(normalise(parts[0]), parts[1], path)

    @property
    def public_version(self) -> str:
        """The version without its local label (`2.14.1+cu130` -> `2.14.1`)."""
        return self.version.split("+", 1)[0]


def normalise(name: str) -> str:
    """PEP 503 normalised distribution name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def platform_tags(glibc: tuple[int, int] = GLIBC, arch: str = ARCH) -> list[str]:
    """Every manylinux tag a system with `glibc` runs; pip does not expand one
    `--platform manylinux_2_36_x86_64` to the older tags itself."""
    major, minor = glibc
    tags = [f"manylinux_{major}_{m}_{arch}" for m in range(minor, 4, -1)]
    legacy = {17: "manylinux2014", 12: "manylinux2010", 5: "manylinux1"}
    return tags + [f"{alias}_{arch}" for m, alias in legacy.items() if minor >= m]


def target_args() -> list[str]:
    """pip options that select wheels for the image's interpreter and platform, not this machine's."""
    args = ["--only-binary=:all:", "--python-version", PYTHON_VERSION, "--implementation", "cp",
            "--abi", "cp" + PYTHON_VERSION.replace(".", "")]
    for tag in platform_tags():
        args += ["--platform", tag]
    return args


def pip(*args: str, python: str = sys.executable) -> None:
    cmd = [python, "-m", "pip", *args]
    print("+", " ".join(cmd), flush=True)
    proc = subprocess.run(cmd)
    if proc.returncode != 0:
        raise WheelhouseError(f"`pip {args[0]}` failed (exit {proc.returncode}); its output is above")


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def source_copy(repo: Path, dest: Path) -> Path:
    """The files a clean checkout of `repo` has (tracked, and untracked but not
    git-ignored), copied to `dest`; the whole tree when `repo` is no git checkout."""
    try:
        listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=repo, check=True,
                                capture_output=True, text=True).stdout.split("\0")
    except (OSError, subprocess.CalledProcessError):
        shutil.copytree(repo, dest, symlinks=True, ignore=shutil.ignore_patterns(".venv", "build", "wheelhouse"))
        return dest
    for rel in filter(None, listed):
        src = repo / rel
        if src.exists() or src.is_symlink():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel, follow_symlinks=False)
    return dest


def build_backend(repo: Path) -> list[str]:
    """pyproject.toml's [build-system] requires: the image builds the project from its tree with them."""
    path = repo / "pyproject.toml"
    try:
        return list(tomllib.loads(path.read_text())["build-system"]["requires"])
    except KeyError as e:
        raise WheelhouseError(f"{path}: no [build-system] requires") from e


def check_torch(wheels: list[Wheel], pins: dict[str, str], required: bool = True) -> None:
    """Exactly one wheel per pinned package, at its pin (a local label such as `+cpu` allowed)."""
    for name, version in pins.items():
        found = [w for w in wheels if w.name == name]
        if not found and not required:
            continue
        if len(found) != 1 or found[0].public_version != version:
            got = ", ".join(w.path.name for w in found) or "none"
            raise WheelhouseError(f"the wheelhouse must hold exactly one {name} wheel, version {version}; found: {got}")


def check_models(project_wheel: Path, repo: Path = REPO) -> dict[str, str]:
    """Every built-in model named by the checkout's models manifest is inside
    `project_wheel`, with the manifest's size (bytes) and sha256; returns name -> sha256."""
    manifest_path = repo / MANIFEST
    try:
        files = json.loads(manifest_path.read_text())["files"]
    except (OSError, KeyError, json.JSONDecodeError) as e:
        raise WheelhouseError(f"{manifest_path}: unreadable models manifest ({e})") from e
    prefix = MANIFEST.parent.as_posix()
    with zipfile.ZipFile(project_wheel) as zf:
        names = set(zf.namelist())
        if f"{prefix}/manifest.json" not in names:
            raise WheelhouseError(f"{project_wheel.name}: lacks {prefix}/manifest.json")
        for name, spec in files.items():
            member = f"{prefix}/{name}"
            if member not in names:
                raise WheelhouseError(f"{project_wheel.name}: lacks the built-in model {member}")
            data = zf.read(member)
            if len(data) != spec["bytes"] or hashlib.sha256(data).hexdigest() != spec["sha256"]:
                raise WheelhouseError(f"{project_wheel.name}: {member} differs from {manifest_path} "
                                      f"({len(data)} bytes, the manifest says {spec['bytes']})")
    return {name: spec["sha256"] for name, spec in files.items()}


def lock_text(wheels: list[Wheel], project: Wheel, pins: dict[str, str], subset: bool) -> str:
    """requirements.lock: one hash-pinned line per third-party wheel, sorted by name."""
    head = [
        f"# {LOCK_NAME}: written by scripts/build_wheelhouse.py (`make wheelhouse`); do not edit.",
        f"# CPython {PYTHON_VERSION}, manylinux_{GLIBC[0]}_{GLIBC[1]}_{ARCH} (the image: python:3.11-slim-bookworm).",
        "# Install: pip install --no-index --find-links WHEELHOUSE --require-hashes -r WHEELHOUSE/" + LOCK_NAME,
        f"# Pins: {' '.join(f'{n}=={v}' for n, v in pins.items())}",
        f"# Project: {project.path.name} sha256={sha256(project.path)} (installed on its own, --no-deps)",
    ]
    if subset:
        head.append("# SUBSET: resolved with --subset; not a wheelhouse the image can be built from")
    body = [f"{w.name}=={w.version} \\\n    --hash=sha256:{sha256(w.path)}" for w in sorted(wheels, key=lambda w: w.name)]
    return "\n".join(head + body) + "\n"


def read_lock(path: Path) -> dict[str, tuple[str, str]]:
    """name -> (version, sha256) of a lock file written by `lock_text`."""
    text = path.read_text()
    return {normalise(n): (v, h) for n, v, h in re.findall(r"^(\S+)==(\S+) \\\n\s+--hash=sha256:([0-9a-f]{64})$",
                                                            text, re.M)}


def build(out: Path, torch_index: str | None = None, subset: list[str] | None = None,
          repo: Path = REPO, python: str = sys.executable) -> Path:
    """Build the wheelhouse into `out` (replaced only once every check passed); returns the lock file."""
    if (sys.platform, platform.machine()) != ("linux", ARCH):
        raise WheelhouseError(f"run on Linux {ARCH}, not {sys.platform} {platform.machine()}: pip evaluates "
                              "dependency markers (torch's Linux-only CUDA wheels) on this machine")
    out = out.resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    staging.chmod(0o755)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            src = source_copy(repo, Path(tmp) / "src")
            pip("wheel", "--no-deps", "-q", "-w", str(staging), str(src), python=python)
        (project_path,) = staging.glob("egopressure-*.whl")
        project = Wheel.parse(project_path)
        check_models(project.path, repo)

        pins = dict(TORCH_PINS)
        if torch_index and subset is None:
            pip("download", *target_args(), "--index-url", torch_index, "-d", str(staging),
                *(f"{n}=={v}" for n, v in TORCH_PINS.items()), python=python)
            pins = {n: w.version for w in map(Wheel.parse, staging.glob("*.whl")) for n in TORCH_PINS if w.name == n}
        constraints = staging / "constraints.txt"
        constraints.write_text("".join(f"{n}=={v}\n" for n, v in pins.items()))
        if subset is None:
            reqs = [f"{project.path}[{EXTRA}]", *IMAGE_EXTRAS, *(f"{n}=={v}" for n, v in pins.items()),
                    *build_backend(repo)]
        else:
            reqs = list(subset)
        pip("download", *target_args(), "-d", str(staging), "-c", str(constraints), "--find-links", str(staging),
            *reqs, python=python)
        constraints.unlink()

        wheels = [Wheel.parse(p) for p in sorted(staging.glob("*.whl"))]
        others = [w for w in wheels if w.name != project.name]
        check_torch(others, TORCH_PINS, required=subset is None)
        (staging / LOCK_NAME).write_text(lock_text(others, project, pins, subset is not None))
        if out.exists():
            shutil.rmtree(out)
        os.replace(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out / LOCK_NAME


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default=str(REPO / "wheelhouse"), help="the wheelhouse folder (replaced)")
    ap.add_argument("--torch-index", default=None,
                    help="take torch/torchvision from this index only (e.g. https://download.pytorch.org/whl/cpu)")
    ap.add_argument("--subset", action="append", default=None, metavar="REQ",
                    help="resolve only this requirement (repeatable): a quick check, not an image's wheelhouse")
    args = ap.parse_args(argv)
    try:
        lock = build(Path(args.out), args.torch_index, args.subset)
    except WheelhouseError as e:
        print(f"build_wheelhouse: {e}", file=sys.stderr)
        return 1
    wheels = len(read_lock(lock))
    size = sum(p.stat().st_size for p in lock.parent.glob("*.whl")) / 2**20
    print(f"{lock.parent}: {wheels} wheels + the project's, {size:.0f} MiB; lock: {lock}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
