"""A plain (non-editable) install of the project's wheel carries what the
demo needs: the configs and the init stage's built-in models are package
data, found inside the installed package, not in a checkout."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

CHECK = r"""
import json, sys
from pathlib import Path
import egopressure
from egopressure.config import CONFIG_DIR, load_config
from egopressure.init.config import InitConfig, resolved_models
from egopressure.stages.registry import STAGES
pkg = Path(egopressure.__file__).resolve().parent
quick = load_config(preset="quick")
models = resolved_models(InitConfig())
print(json.dumps({"package": str(pkg), "configs": str(CONFIG_DIR), "quick_init": quick.init.mask_refine,
                  "models": {k: str(p) for k, p in models.items()},
                  "code": STAGES["init"].definition.code_version()}))
"""


@pytest.mark.slow
def test_the_wheel_installed_without_the_checkout_finds_its_configs_and_models(tmp_path):
    src = tmp_path / "src"  # the checkout's files (tracked and untracked, not ignored): no build/ left from before
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, check=True,
                            capture_output=True, text=True).stdout.split("\0")
    for rel in filter(None, listed):
        if (REPO / rel).exists() or (REPO / rel).is_symlink():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, src / rel, follow_symlinks=False)
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheels), str(src)], check=True, capture_output=True, text=True)
    (wheel,) = wheels.glob("egopressure-*.whl")
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-compile", "-q", "--target", str(site),
                    str(wheel)], check=True, capture_output=True, text=True)
    env = {**os.environ, "PYTHONPATH": str(site)}  # before the checkout's editable install on sys.path
    p = subprocess.run([sys.executable, "-c", CHECK], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads(p.stdout.strip().splitlines()[-1])
    pkg = Path(got["package"])
    assert pkg.is_relative_to(site), got
    assert Path(got["configs"]).is_relative_to(pkg) and got["quick_init"] == "none"
    assert got["models"] and all(Path(m).is_relative_to(pkg) and Path(m).is_file() for m in got["models"].values())
    # the same code version as the checkout's: the shipped sources and models are the checkout's
    from egopressure.stages.registry import STAGES

    assert got["code"] == STAGES["init"].definition.code_version()
    cli = subprocess.run([sys.executable, "-m", "deployments.cli", "config", "--defaults"], cwd=tmp_path, env=env,
                         capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr[-2000:]
    assert cli.stdout == (REPO / "configs" / "default.yaml").read_text()
