import numpy as np
import pytest
import trimesh

from egopressure.rig.camera import Intrinsics
from egopressure.synth.raster import grid_samples, rasterize, vertex_normals
from egopressure.synth.rig import SensorModel


def _sensor(dist=(-0.06, 0.02, 3e-4, -2e-4, 0.0, 0, 0, 0)):
    return SensorModel.build(Intrinsics(150.0, 151.0, 79.3, 60.1, 160, 120, np.array(dist)))


def _sphere(center=(0.01, -0.005, 0.3), radius=0.05):
    m = trimesh.creation.icosphere(3, radius=radius)
    return np.asarray(m.vertices) + np.array(center), np.asarray(m.faces)


def test_matches_ray_casting_through_distorted_pixels():
    """Coverage and depth at every distorted pixel centre equal trimesh ray casting."""
    s = _sensor()
    V, F = _sphere()
    ideal, dist = s.project(V)
    fr = rasterize(s.ideal, ideal, dist, V[:, 2], F)
    mesh = trimesh.Trimesh(V, F, process=False)
    rays = s.rays.reshape(-1, 3)
    loc, idx, _ = mesh.ray.intersects_location(np.zeros_like(rays), rays, multiple_hits=False)
    ref = np.zeros(len(rays), bool)
    ref[idx] = True
    assert ref.sum() > 1000
    assert np.array_equal(fr.covered.reshape(-1), ref)
    np.testing.assert_allclose(fr.depth.reshape(-1)[idx], loc[:, 2], atol=1e-6)


def test_perspective_correct_barycentrics_interpolate_positions():
    s = _sensor()
    V, F = _sphere()
    ideal, dist = s.project(V)
    fr = rasterize(s.ideal, ideal, dist, V[:, 2], F)
    pts = fr.interpolate(V, F)[fr.covered]
    on_ray = s.rays[fr.covered] * fr.depth[fr.covered][:, None]
    np.testing.assert_allclose(pts, on_ray, atol=2e-6)


def test_splitting_large_faces_changes_nothing():
    """Faces split in the plane (exactly) render the same pixels, depth and barycentrics."""
    s = _sensor()
    V = np.array([[-0.5, -0.4, 0.6], [0.6, -0.3, 0.9], [0.0, 0.5, 0.4], [0.4, 0.4, 1.2]])
    F = np.array([[0, 2, 1], [1, 2, 3]])
    ideal, dist = s.project(V)
    a = rasterize(s.ideal, ideal, dist, V[:, 2], F, margin=3.0)
    b = rasterize(s.ideal, ideal, dist, V[:, 2], F, margin=3.0, plane_to_out=s.ideal_to_distorted, max_bbox_px=64)
    assert a.covered.sum() > 5000
    assert np.array_equal(a.face, b.face)
    np.testing.assert_allclose(a.depth, b.depth, rtol=1e-6)
    np.testing.assert_allclose(a.bary, b.bary, atol=1e-5)


def test_nearest_surface_wins_and_backfaces_cull():
    s = SensorModel.build(Intrinsics(100.0, 100.0, 49.5, 49.5, 100, 100))
    # Two parallel squares facing the camera (counter-clockwise seen from the camera), near one smaller.
    def quad(z, h):
        return np.array([[-h, -h, z], [-h, h, z], [h, h, z], [h, -h, z]])

    V = np.concatenate([quad(1.0, 0.3), quad(0.5, 0.05)])
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    ideal, dist = s.project(V)
    fr = rasterize(s.ideal, ideal, dist, V[:, 2], F)
    assert fr.face[49, 49] in (2, 3) and fr.depth[49, 49] == pytest.approx(0.5)
    assert fr.face[25, 49] in (0, 1) and fr.depth[25, 49] == pytest.approx(1.0)
    flipped = rasterize(s.ideal, ideal, dist, V[:, 2], F[:, ::-1], cull_backfaces=True)
    assert not flipped.covered.any()
    kept = rasterize(s.ideal, ideal, dist, V[:, 2], F, cull_backfaces=True)
    assert np.array_equal(kept.face, fr.face)


def test_orthographic_keeps_smallest_key():
    samples = grid_samples(20, 30)
    V = np.array([[0, 0, 5.0], [29, 0, 5.0], [0, 19, 5.0], [0, 0, 2.0], [29, 0, 2.0], [0, 19, 2.0]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    fr = rasterize(samples, V[:, :2], V[:, :2], V[:, 2], F, perspective=False)
    assert fr.depth[2, 2] == pytest.approx(2.0)
    assert not fr.covered[19, 29]


def test_vertex_normals_point_outward():
    V, F = _sphere(center=(0, 0, 0))
    n = vertex_normals(V, F)
    assert np.all((n * V).sum(axis=1) > 0.99 * np.linalg.norm(V, axis=1))
