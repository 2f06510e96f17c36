import numpy as np
import pytest
import torch

from egopressure.learn.models.keypoint_map import HAND_BONES, KeypointDepthMapConfig, keypoint_depth_map


def _hand(n=21):
    kp = np.stack([np.linspace(5, 55, n), np.full(n, 20.0)], axis=1)
    depth = np.linspace(400.0, 600.0, n)
    return kp, depth


def test_bones_form_a_tree_over_21_joints():
    assert len(HAND_BONES) == 20
    children = sorted(c for _, c in HAND_BONES)
    assert children == list(range(1, 21))
    assert all(p < c for p, c in HAND_BONES)


def test_disc_values_and_zbuffer():
    kp = np.zeros((21, 2))
    depth = np.full(21, -1.0)       # all skipped ...
    kp[0], depth[0] = (10, 12), 450.0
    kp[1], depth[1] = (12, 12), 300.0  # ... but two overlapping joints
    m = keypoint_depth_map(kp, depth, (24, 32), KeypointDepthMapConfig(radius_px=3))
    assert isinstance(m, np.ndarray) and m.shape == (24, 32) and m.dtype == np.float32
    assert m[12, 10] == pytest.approx(0.300)   # nearer joint wins where both cover
    assert m[12, 7] == pytest.approx(0.450)    # only joint 0 covers (distance 3)
    assert m[12, 6] == 0.0                     # outside both discs
    assert m[12, 15] == pytest.approx(0.300) and m[12, 16] == 0.0
    np.testing.assert_allclose(np.unique(m), [0.0, 0.3, 0.45], rtol=1e-6)
    # disc of radius 3 around an integer centre: 29 pixel centres
    single = keypoint_depth_map(np.array([[20.0, 10.0]] * 21), np.r_[500.0, np.full(20, np.nan)], (24, 32),
                                KeypointDepthMapConfig(radius_px=3))
    assert (single > 0).sum() == 29
    assert np.allclose(single[single > 0], 0.5)


def test_skeleton_interpolates_depth_along_bones():
    kp, depth = _hand()
    cfg = KeypointDepthMapConfig(mode="skeleton", radius_px=1.0, depth_scale_mm=1.0)
    m = keypoint_depth_map(kp, depth, (40, 64), cfg)
    # the wrist->thumb bone runs from x=5 (400 mm) to x=7.5 (410 mm) at y=20; the
    # pixel halfway between two joints carries the interpolated depth
    row = m[20]
    assert row[6] == pytest.approx(404.0, abs=1e-3)  # 1 px along the 2.5 px, 10 mm bone
    # all bones from the wrist start at x=5 (400 mm); the nearest wins at the wrist
    assert row[5] == pytest.approx(400.0)
    # depth increases monotonically along this straight chain of joints
    nz = row[5:56]
    assert np.all(np.diff(nz) >= -1e-3)
    # a pixel far from the skeleton stays empty
    assert m[0, 0] == 0.0


def test_batched_torch_matches_single_numpy():
    kp, depth = _hand()
    kp_b = torch.tensor(np.stack([kp, kp + 3]), dtype=torch.float32)
    dep_b = torch.tensor(np.stack([depth, depth * 1.1]), dtype=torch.float32)
    for mode in ("disc", "skeleton"):
        cfg = KeypointDepthMapConfig(mode=mode)
        mb = keypoint_depth_map(kp_b, dep_b, (40, 64), cfg)
        assert isinstance(mb, torch.Tensor) and mb.shape == (2, 40, 64)
        m1 = keypoint_depth_map(kp + 3, depth * 1.1, (40, 64), cfg)
        np.testing.assert_allclose(mb[1].numpy(), m1, rtol=1e-6)


def test_bad_input():
    with pytest.raises(ValueError, match="keypoints_px"):
        keypoint_depth_map(np.zeros((20, 2)), np.zeros(20), (8, 8))
    with pytest.raises(ValueError, match="depth_mm"):
        keypoint_depth_map(np.zeros((21, 2)), np.zeros(20), (8, 8))
