import math

import numpy as np
import pytest
import torch

from egopressure.render import OrthographicPadCamera, PinholeCameras, opencv_to_raster, raster_to_opencv
from egopressure.render.cameras import pixel_centers
from egopressure.rig.camera import Intrinsics, look_at, project_points
from egopressure.rig.pad import GRID_COLS, GRID_ROWS, grid_to_pad_xy


def test_opencv_raster_round_trip():
    uv = torch.randn(100, 2, dtype=torch.float64) * 300
    assert torch.allclose(raster_to_opencv(opencv_to_raster(uv)), uv, rtol=0, atol=1e-12)
    xy = torch.rand(100, 2, dtype=torch.float64) * 300
    assert torch.allclose(opencv_to_raster(raster_to_opencv(xy)), xy, rtol=0, atol=1e-12)
    # The centre of OpenCV pixel (0, 0) is the centre of raster pixel [0, 1) x [0, 1).
    assert torch.equal(opencv_to_raster(torch.zeros(2)), torch.full((2,), 0.5))


def test_pixel_centers_layout():
    c = pixel_centers((3, 5))
    assert c.shape == (3, 5, 2)
    assert torch.equal(c[2, 4], torch.tensor([4.5, 2.5]))  # (x = col + .5, y = row + .5)


def _rig_camera(seed=0):
    rng = np.random.default_rng(seed)
    eye = np.array([0.3, -0.2, -0.4]) + rng.normal(scale=0.05, size=3)
    R, T = look_at(eye, np.array([0.0, 0.0, -0.03]))
    intr = Intrinsics(fx=610.0, fy=605.0, cx=318.4, cy=241.7, width=640, height=480)
    return intr, R, T


def test_pinhole_matches_rig_projection():
    intr, R, T = _rig_camera()
    pts = np.random.default_rng(1).uniform(-0.1, 0.1, size=(50, 3)) + [0, 0, -0.03]
    cams = PinholeCameras(torch.tensor(intr.K), torch.tensor(R), torch.tensor(T), intr.size)
    uv = cams.project_opencv(torch.tensor(pts)[None])[0, 0]
    np.testing.assert_allclose(uv.numpy(), project_points(pts, R, T, intr), atol=1e-9)
    xy, z = cams.project(torch.tensor(pts)[None])
    np.testing.assert_allclose(xy[0, 0].numpy(), project_points(pts, R, T, intr) + 0.5, atol=1e-9)
    np.testing.assert_allclose(z[0, 0].numpy(), (pts @ R.T + T)[:, 2], atol=1e-12)


def test_pinhole_batch_shapes():
    intr, R, T = _rig_camera()
    K = torch.tensor(intr.K).expand(7, 3, 3)
    Rs, Ts = torch.tensor(R).expand(7, 3, 3), torch.tensor(T).expand(7, 3)
    verts = torch.randn(2, 10, 3, dtype=torch.float64) * 0.05 + torch.tensor([0, 0, -0.03], dtype=torch.float64)
    shared = PinholeCameras(K, Rs, Ts, (480, 640))
    assert shared.batch_shape == (7,)
    xy, z = shared.project(verts)
    assert xy.shape == (2, 7, 10, 2) and z.shape == (2, 7, 10)
    # Per-(frame, view) cameras: frame 1 gets a crop (shifted principal point, zoom).
    Kb = torch.tensor(intr.K).expand(2, 7, 3, 3).clone()
    Kb[1, :, :2, :2] *= 2
    Kb[1, :, 0, 2] -= 100
    per_frame = PinholeCameras(Kb, Rs.expand(2, 7, 3, 3), Ts.expand(2, 7, 3), (480, 640))
    assert per_frame.batch_shape == (2, 7)
    xy2, z2 = per_frame.project(verts)
    assert torch.allclose(xy2[0], xy[0])
    uv0 = raster_to_opencv(xy[1])
    expect = (uv0 - torch.tensor([intr.cx, intr.cy])) * 2 + torch.tensor([intr.cx - 100, intr.cy])
    assert torch.allclose(raster_to_opencv(xy2[1]), expect)
    with pytest.raises(ValueError, match="batch"):
        per_frame.project(verts[:1])


def test_pinhole_bad_shapes():
    with pytest.raises(ValueError, match="K"):
        PinholeCameras(torch.eye(4), torch.eye(3), torch.zeros(3), (10, 10))
    with pytest.raises(ValueError, match="leading dims"):
        PinholeCameras(torch.eye(3).expand(3, 3, 3), torch.eye(3).expand(2, 3, 3), torch.zeros(3, 3), (10, 10))
    with pytest.raises(ValueError, match="image_size"):
        PinholeCameras(torch.eye(3), torch.eye(3), torch.zeros(3), (0, 10))
    cams = PinholeCameras(torch.eye(3), torch.eye(3), torch.zeros(3), (10, 10))
    with pytest.raises(ValueError, match="verts"):
        cams.project(torch.zeros(5, 3))


def test_pixel_rays_hit_their_pixels():
    intr, R, T = _rig_camera()
    cams = PinholeCameras(torch.tensor(intr.K), torch.tensor(R), torch.tensor(T), (48, 64))
    origin, dirs = cams.pixel_rays()
    pts = origin[0] + 0.5 * dirs[0]  # (H, W, 3)
    xy, _ = cams.project(pts.reshape(1, -1, 3))
    assert torch.allclose(xy[0, 0], pixel_centers((48, 64), dtype=torch.float64).reshape(-1, 2), atol=1e-9)


def test_pad_camera_is_the_sensel_grid():
    cam = OrthographicPadCamera()
    assert cam.image_size == (GRID_ROWS, GRID_COLS) == (105, 185)
    rows, cols = np.meshgrid(np.arange(GRID_ROWS), np.arange(GRID_COLS), indexing="ij")
    x, y = grid_to_pad_xy(cols + 0.5, rows + 0.5)
    z = -np.linspace(0, 0.05, x.size).reshape(x.shape)
    pts = torch.tensor(np.stack([x, y, z], -1).reshape(1, -1, 3))
    xy, depth = cam.project(pts)
    centres = pixel_centers(cam.image_size, dtype=torch.float64).reshape(-1, 2)
    assert torch.allclose(xy[0, 0], centres, atol=1e-9)
    assert torch.allclose(depth[0, 0], -pts[0, :, 2])
    # Cell (r, c) centre in OpenCV pixels is (c, r).
    uv = cam.project_opencv(pts)[0, 0].reshape(GRID_ROWS, GRID_COLS, 2)
    assert torch.allclose(uv[3, 7], torch.tensor([7.0, 3.0], dtype=torch.float64), atol=1e-9)
    assert math.isinf(cam.znear) and cam.znear < 0
