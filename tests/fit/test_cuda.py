"""The fitting stages on CUDA (`runtime.device=cuda`) give the CPU's results
within a stated tolerance: β-calibration, pose and shape of the tiny simulated
session from the ground-truth stand-ins (`sim_setup`), with the short schedule
of `fit_workspace`, once on each device into its own store.

Tolerances: float32 reductions run in another order on the GPU, and Adam
amplifies the differences over its iterations, so results are compared as a
lab would: joints within 1.5 mm (mean), the betas within 0.2 (L2), the final
losses within 10 %.

Marked `cuda`: skipped without a GPU (CI has none), run by `scripts/gpu-check.sh`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sim_setup, fit_workspace

from fit_workspace import CALIBRATION_CFG, POSE_CFG  # noqa: E402

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]


def _run(session_dir, root, device):
    from sim_setup import prepare_session

    from egopressure.fit.config import ShapeConfig
    from egopressure.stages.calibration import run_calibration
    from egopressure.stages.pose import run_pose
    from egopressure.stages.shape import run_shape

    seqs = prepare_session(session_dir, root)
    cal = next(s for s in seqs.values() if s.is_calibration)
    ges = next(s for s in seqs.values() if not s.is_calibration)
    rc = run_calibration(cal.store, cal.ingest, cal.sync, cal.init, CALIBRATION_CFG, device=device)
    rp = run_pose(ges.store, ges.ingest, ges.sync, ges.init, rc.ref, POSE_CFG, device=device)
    rs = run_shape(ges.store, ges.ingest, ges.sync, ges.init, rp.ref, ShapeConfig(), device=device)
    return rc, rp, rs


def test_calibration_pose_and_shape_on_cuda_match_cpu(sim_session_dir, tmp_path):
    torch.set_num_threads(1)
    cpu = _run(sim_session_dir, tmp_path / "cpu", "cpu")
    gpu = _run(sim_session_dir, tmp_path / "cuda", "cuda")
    with h5py.File(cpu[0].ref.path, "r") as a, h5py.File(gpu[0].ref.path, "r") as b:
        assert np.linalg.norm(a["betas"][()] - b["betas"][()]) < 0.2
    with h5py.File(cpu[1].ref.path, "r") as a, h5py.File(gpu[1].ref.path, "r") as b:
        ann = a["has_annotation"][()] & b["has_annotation"][()]
        assert ann.sum() >= 0.9 * a["has_annotation"][()].sum()
        err = np.linalg.norm(a["joints"][()][ann] - b["joints"][()][ann], axis=-1)
        assert err.mean() < 0.0015, f"pose joints differ by {1000 * err.mean():.2f} mm on average"
    for r_cpu, r_gpu in ((cpu[1], gpu[1]), (cpu[2], gpu[2])):
        for k in ("L_M", "L_D"):
            assert r_gpu.metrics[k] == pytest.approx(r_cpu.metrics[k], rel=0.10), k
