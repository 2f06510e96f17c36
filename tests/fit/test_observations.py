"""Observation crops (egopressure.fit.observations): crop intrinsics, depth
splatting and the obstacle pre-render."""

from __future__ import annotations

import numpy as np
import pytest

from egopressure.fit.observations import CropWindow, obstacle_depth_raycast, splat_depth


def test_crop_window_maps_its_edges_to_the_crop_edges():
    K = np.array([[300.0, 0, 160.0], [0, 300.0, 90.0], [0, 0, 1]])
    win = CropWindow(x0=100.0, y0=40.0, side=50.0)
    for S in (16, 50, 64):
        Kc = win.K(K, S)
        # a point seen at OpenCV pixel u (centres at integers) lands at (u - x0 + 0.5) S / L - 0.5
        X = np.array([0.02, -0.01, 0.5])
        u = K @ X / X[2]
        uc = Kc @ X / X[2]
        s = S / win.side
        assert uc[0] == pytest.approx((u[0] - win.x0 + 0.5) * s - 0.5)
        assert uc[1] == pytest.approx((u[1] - win.y0 + 0.5) * s - 0.5)
        # the window's left / right edges (pixel corners) are the crop's
        for u_edge, want in ((win.x0 - 0.5, -0.5), (win.x0 + win.side - 0.5, S - 0.5)):
            xz = (u_edge - K[0, 2]) / K[0, 0]
            assert Kc[0, 0] * xz + Kc[0, 2] == pytest.approx(want)
    assert win.native_size == 50


def test_splat_depth_nearest_wins():
    K = np.array([[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]])
    # two points on the optical axis of pixel (3, 3)... and one off to the side
    pts = np.array([[0.0, 0.0, 0.8], [0.0, 0.0, 0.5], [0.1, 0.0, 1.0]])
    d = splat_depth(pts, K, 8, splat=1)
    assert d.shape == (8, 8) and d.dtype == np.float32
    u = int(np.floor(K[0, 2] + 0.5))
    assert d[u, u] == pytest.approx(0.5)
    assert d[u, int(np.floor(10 * 0.1 / 1.0 + 3.5 + 0.5))] == pytest.approx(1.0)
    assert (d > 0).sum() == 2
    assert splat_depth(np.zeros((0, 3)), K, 8, 1).sum() == 0
    assert (splat_depth(pts[1:2], K, 8, splat=3) > 0).sum() == 9


def test_obstacle_depth_raycast_box_below_camera():
    # camera at the origin looking down +z onto a box whose top is at z = 0.5
    K = np.array([[[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]]])
    R = np.eye(3)[None]
    T = np.zeros((1, 3))
    boxes = np.array([[[-0.05, -0.05, 0.5], [0.05, 0.05, 0.6]]])
    d = obstacle_depth_raycast(boxes, K, R, T, 16)
    assert d.shape == (1, 16, 16)
    assert d[0, 7, 7] == pytest.approx(0.5, abs=1e-6)
    assert np.isinf(d[0, 0, 0])  # ray at ~20 deg misses the 10 cm box
    assert np.all(d[np.isfinite(d)] >= 0.5 - 1e-6)
