"""Fixtures of the renderer tests; helpers live in render_helpers.py (this
folder is put on sys.path for them, the suite runs with --import-mode=importlib)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from render_helpers import hand_mesh  # noqa: E402


@pytest.fixture(scope="session")
def hand_trimesh():
    return hand_mesh()


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Run the render tests on one intra-op thread: their tensors are mid-sized,
    and on a busy 2-core machine OpenMP's spinning barriers cost far more than
    the second thread gains. Restored after each test."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
