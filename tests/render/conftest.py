"""Fixtures of the renderer tests; helpers live in render_helpers.py (this
folder is put on sys.path for them, the suite runs with --import-mode=importlib)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from render_helpers import hand_mesh  # noqa: E402


@pytest.fixture(scope="session")
def hand_trimesh():
    return hand_mesh()
