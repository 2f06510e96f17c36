"""A small fitting workspace for the calibration and pose tests: the tiny
simulated session's sequences through ingest and the sync / init stand-ins
(`sim_setup`), the β-calibration and the pose stage with a short schedule,
and the ground truth to score them. Built once per test process (per
session folder) and shared by tests/fit/test_calibration.py and
tests/fit/test_pose_optimization.py."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sim_setup (the importlib import mode adds no path)

from egopressure.fit.config import CalibrationConfig, PoseConfig, RenderObjectiveConfig  # noqa: E402
from egopressure.stages.contract import StageResult  # noqa: E402

POSE_CFG = PoseConfig(render=RenderObjectiveConfig(crop_schedule=((32, 12),)), first_batch_iterations_factor=1.0)
"""A short schedule (one 32-pixel level, 12 Adam iterations per batch): ~1 s per frame on one core,
enough to beat the init stand-in clearly."""
CALIBRATION_CFG = CalibrationConfig(pose=POSE_CFG)


@dataclass
class FitWorkspace:
    session_dir: Path
    root: Path
    calibration_seq: object  # sim_setup.SimSequence
    gesture_seq: object
    calibration: StageResult
    pose: StageResult


_CACHE: dict[str, FitWorkspace] = {}


def fit_workspace(session_dir: Path, root: Path) -> FitWorkspace:
    key = str(session_dir)
    if key in _CACHE:
        return _CACHE[key]
    import torch

    torch.set_num_threads(1)
    from sim_setup import prepare_session

    from egopressure.stages.calibration import run_calibration
    from egopressure.stages.pose import run_pose

    seqs = prepare_session(session_dir, root)
    cal = next(s for s in seqs.values() if s.is_calibration)
    ges = next(s for s in seqs.values() if not s.is_calibration)
    rc = run_calibration(cal.store, cal.ingest, cal.sync, cal.init, CALIBRATION_CFG, device="cpu")
    rp = run_pose(ges.store, ges.ingest, ges.sync, ges.init, rc.ref, POSE_CFG, device="cpu")
    ws = FitWorkspace(Path(session_dir), Path(root), cal, ges, rc, rp)
    _CACHE[key] = ws
    return ws


def groundtruth_hand(session_dir: Path, name: str):
    """(joints (T, 21, 3), vertices (T, 778, 3), betas (10,)) of the simulator's hand, metres."""
    import torch

    from egopressure.hand import HandLayer
    from egopressure.hand.synthetic import synthetic_hand
    from egopressure.synth import load_groundtruth

    gt = load_groundtruth(session_dir, name)
    layer = HandLayer(synthetic_hand(gt.attrs["hand_side"]))
    T = gt.n_frames
    betas = np.asarray(gt.mano["betas"], np.float64)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    with torch.no_grad():
        out = layer(t(np.repeat(betas[None], T, 0)), full_pose=t(gt.mano["full_pose"]), transl=t(gt.mano["transl"]))
    return out.keypoints.numpy(), out.vertices.numpy(), betas


def hand_from_params(betas: np.ndarray, full_pose: np.ndarray, transl: np.ndarray, side: str = "right"):
    """(joints (T, 21, 3), vertices (T, 778, 3)) of the synthetic hand; betas (10,) or (T, 10)."""
    import torch

    from egopressure.hand import HandLayer
    from egopressure.hand.synthetic import synthetic_hand

    layer = HandLayer(synthetic_hand(side))
    T = len(full_pose)
    b = np.array(np.broadcast_to(np.asarray(betas, np.float64), (T, 10)))
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    with torch.no_grad():
        out = layer(t(b), full_pose=t(full_pose), transl=t(transl))
    return out.keypoints.numpy(), out.vertices.numpy()


def canonical_vertices(betas: np.ndarray, side: str = "right") -> np.ndarray:
    """(778, 3) vertices of the shape `betas` in the canonical (flat, zero) pose, metres."""
    return hand_from_params(betas, np.zeros((1, 48)), np.zeros((1, 3)), side)[1][0]


TIPS = [4, 8, 12, 16, 20]
"""Fingertip keypoints of the 21-keypoint convention."""
