"""egopressure.tracking.interpolate: slerp between tracked frames, no extrapolation."""

import numpy as np
from scipy.spatial.transform import Rotation

from egopressure.tracking.interpolate import interpolate_poses
from tracking.marker_synth import rotation_error_deg


def poses(n, rng):
    R = Rotation.from_rotvec(np.linspace(0, 1, n)[:, None] * np.array([0.3, -0.2, 0.5])).as_matrix()
    C = np.column_stack([np.linspace(-0.1, 0.1, n), np.linspace(0.2, 0.3, n), np.full(n, -0.5)])
    T = -np.einsum("fij,fj->fi", R, C)
    return R, T, C


def test_fills_between_tracked_frames_along_the_motion():
    R, T, C = poses(11, None)
    tracked = np.zeros(11, bool)
    tracked[[0, 10]] = True
    R_i, T_i, filled = interpolate_poses(R, T, tracked)
    assert filled[1:10].all() and not filled[[0, 10]].any()
    # constant-rate rotation and straight-line motion are reproduced exactly
    assert np.max(rotation_error_deg(R_i, R)) < 1e-6
    C_i = -np.einsum("fji,fj->fi", R_i, T_i)
    assert np.allclose(C_i, C, atol=1e-12)


def test_uses_timestamps():
    R, T, _ = poses(3, None)
    tracked = np.array([True, False, True])
    times = np.array([0.0, 3.0, 4.0])  # the middle frame is 3/4 of the way
    R_i, _, _ = interpolate_poses(R, T, tracked, times)
    expect = Rotation.from_matrix(R[[0, 2]])
    mid = (expect[0] * Rotation.from_rotvec(0.75 * (expect[0].inv() * expect[1]).as_rotvec())).as_matrix()
    assert rotation_error_deg(R_i[1], mid) < 1e-6


def test_never_extrapolates_and_respects_the_gap_limit():
    R, T, _ = poses(12, None)
    tracked = np.zeros(12, bool)
    tracked[[2, 4, 11]] = True
    R_i, T_i, filled = interpolate_poses(R, T, tracked, max_gap_frames=3)
    assert np.isnan(R_i[:2]).all() and np.isnan(T_i[:2]).all() and not filled[:2].any()
    assert filled[3] and not filled[5:11].any() and np.isnan(T_i[5:11]).all()  # gap of 6 > 3
    assert np.allclose(R_i[[2, 4, 11]], R[[2, 4, 11]])


def test_fewer_than_two_tracked_frames_fill_nothing():
    R, T, _ = poses(5, None)
    tracked = np.array([False, False, True, False, False])
    R_i, T_i, filled = interpolate_poses(R, T, tracked)
    assert not filled.any() and np.isfinite(R_i[2]).all() and np.isnan(R_i[[0, 1, 3, 4]]).all()
