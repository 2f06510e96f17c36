"""Shared fixtures of the init tests: a tiny random InitNet exported to ONNX
(tests of the runners do not depend on the trained built-in weights)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sim_helpers (the importlib import mode adds no path)


@pytest.fixture(scope="session")
def tiny_net():
    from egopressure.init.training.nets import InitNet

    torch.manual_seed(0)
    net = InitNet(width=0.25)
    # Non-trivial BatchNorm statistics, so parity tests exercise them.
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
    return net.eval()


@pytest.fixture(scope="session")
def tiny_onnx(tiny_net, tmp_path_factory):
    from egopressure.init.training.nets import export_onnx

    return export_onnx(tiny_net, tmp_path_factory.mktemp("tiny_onnx"))


@pytest.fixture(scope="session")
def right_hand():
    from egopressure.hand.synthetic import synthetic_hand

    return synthetic_hand("right")
