import numpy as np
import pytest

from egopressure.rig.camera import CameraCalibration, Intrinsics, rt_to_matrix
from egopressure.rig.registration import depth_pixel_rays, register_depth_to_color


def _device():
    color = Intrinsics(160.0, 160.0, 159.5, 89.5, 320, 180, np.array([0.05, -0.01, 0.001, 0, 0, 0, 0, 0]))
    depth = Intrinsics(126.0, 126.0, 79.5, 71.5, 160, 144, np.array([0.08, -0.02, 0, 0.001, 0, 0, 0, 0]))
    a = np.deg2rad(3.0)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return CameraCalibration("1", color, depth, rt_to_matrix(R, [-0.032, 0.002, 0.004]), np.eye(4))


def test_plane_registers_to_its_colour_depth():
    """A fronto-parallel plane at z = 0.6 m in the colour frame, measured by the
    depth sensor, must come back as z = 0.6 m in the colour view."""
    calib = _device()
    rays = depth_pixel_rays(calib.depth)            # depth-frame rays
    c2d = np.linalg.inv(calib.depth_to_color)
    # plane n.X = d in the colour frame -> in the depth frame
    n_c, d_c = np.array([0, 0, 1.0]), 0.6
    n_d = c2d[:3, :3] @ n_c
    d_d = d_c + n_c @ (calib.depth_to_color[:3, :3] @ np.zeros(3) - calib.depth_to_color[:3, 3]) * -1
    # a point X_d on the plane satisfies n_c.(R X_d + t) = d_c  ->  (R^T n_c).X_d = d_c - n_c.t
    R, t = calib.depth_to_color[:3, :3], calib.depth_to_color[:3, 3]
    n_d, d_d = R.T @ n_c, d_c - n_c @ t
    z = d_d / (rays @ n_d)
    depth_mm = np.round(z * 1000).astype(np.uint16)
    reg = register_depth_to_color(depth_mm, calib)
    valid = reg > 0
    assert valid.mean() > 0.5                       # most of the colour view is covered
    np.testing.assert_allclose(reg[valid], 0.6, atol=1.5e-3)  # mm quantisation + splat


def test_nearest_surface_wins_and_zero_stays_empty():
    calib = _device()
    depth_mm = np.zeros((144, 160), np.uint16)
    depth_mm[60:80, 70:90] = 500
    depth_mm[65:75, 75:85] = 400                    # a nearer object in front
    reg = register_depth_to_color(depth_mm, calib)
    assert reg.max() > 0 and np.isclose(reg[reg > 0].min(), 0.4, atol=0.01)
    assert (reg == 0).mean() > 0.9
    assert register_depth_to_color(np.zeros((144, 160), np.uint16), calib).max() == 0


def test_wrong_depth_size_is_an_error():
    with pytest.raises(ValueError, match="depth image is"):
        register_depth_to_color(np.zeros((10, 10), np.uint16), _device())
