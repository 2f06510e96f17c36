import cv2
import numpy as np
import pytest
import trimesh

from egopressure.rig.camera import project_points
from egopressure.rig.markers import default_marker_layout
from egopressure.synth.imaging import (
    IR_SATURATION, MarkerState, MeshLayer, NoiseParams, ShadowMaps, hand_shadow_maps, render_color, render_depth_ir,
    scene_background,
)
from egopressure.synth.raster import vertex_normals
from egopressure.synth.rig import SensorModel, make_rig_calibration, world_to_depth_rt
from egopressure.synth.scene import PlanarScene


@pytest.fixture(scope="module")
def setup():
    calib = make_rig_calibration(0, color_scale=0.125, depth_scale=0.5)
    return calib, PlanarScene("white", 0), default_marker_layout()


def _ball(center, r=0.02):
    m = trimesh.creation.icosphere(3, radius=r)
    V = np.asarray(m.vertices) + center
    F = np.asarray(m.faces)
    return MeshLayer(V, F, vertex_normals(V, F), np.full((len(V), 3), 0.4, np.float32), np.full(len(V), 0.6),
                     np.ones(len(F), bool))


def _blobs(ir):
    n, lab, stats, cent = cv2.connectedComponentsWithStats((ir >= IR_SATURATION).astype(np.uint8), connectivity=8)
    return cent[1:], stats[1:, cv2.CC_STAT_AREA]


def test_lit_markers_are_saturated_blobs_where_the_calibration_projects_them(setup):
    calib, scene, markers = setup
    cam = calib["3"]
    R, T = world_to_depth_rt(cam)
    s = SensorModel.build(cam.depth)
    bg = scene_background(scene, s, R, T)
    state = MarkerState(markers.positions, np.ones(len(markers), bool))
    depth, ir, vis, uv = render_depth_ir(s, R, T, bg, None, state, np.random.default_rng(0))
    assert vis.all()
    cent, area = _blobs(ir)
    assert len(cent) == len(markers) and np.all((area >= 5) & (area <= 30))  # a few pixels wide
    ref = project_points(markers.positions, R, T, cam.depth)
    err = np.linalg.norm(cent[:, None] - ref[None], axis=2).min(axis=1)
    assert err.max() < 0.5
    assert np.all(depth[ir >= IR_SATURATION] == 0)  # saturated IR gives no depth
    off = MarkerState(markers.positions, np.zeros(len(markers), bool))
    _, ir_off, vis_off, _ = render_depth_ir(s, R, T, bg, None, off, np.random.default_rng(0))
    assert not vis_off.any() and ir_off.max() < IR_SATURATION


def test_hand_occludes_markers(setup):
    calib, scene, markers = setup
    cam = calib["3"]
    R, T = world_to_depth_rt(cam)
    s = SensorModel.build(cam.depth)
    bg = scene_background(scene, s, R, T)
    # A ball on the line of sight of marker "L", between it and the sensor.
    p = markers.position("L")
    centre = -R.T @ T
    ball = _ball(p + 0.3 * (centre - p), r=0.015)
    state = MarkerState(markers.positions, np.ones(len(markers), bool))
    _, ir, vis, _ = render_depth_ir(s, R, T, bg, ball, state, np.random.default_rng(0))
    assert not vis[markers.index("L")] and vis.sum() == len(markers) - 1
    assert len(_blobs(ir)[0]) == len(markers) - 1


def test_depth_is_z_in_the_depth_sensor_frame_with_kinect_like_noise(setup):
    calib, scene, _ = setup
    cam = calib["1"]
    R, T = world_to_depth_rt(cam)
    s = SensorModel.build(cam.depth)
    bg = scene_background(scene, s, R, T)
    depth, ir, _, _ = render_depth_ir(s, R, T, bg, None, None, np.random.default_rng(1))
    valid = depth > 0
    assert 0.9 < valid.mean() < 1.0  # some holes
    def to_world(z):
        return (s.rays * z[..., None] - T) @ R  # depth-sensor frame -> world: R^T (p - T)

    exact = to_world(np.where(np.isfinite(bg.depth), bg.depth, 0.0))
    on_pad = valid & (np.abs(exact[..., 2]) < 1e-6) & (np.abs(exact[..., 0]) < 0.1) & (np.abs(exact[..., 1]) < 0.06)
    assert on_pad.sum() > 2000
    world = to_world(depth.astype(np.float64) / 1000.0)
    dz = world[on_pad, 2]  # the pad plane, z = 0
    assert abs(np.median(dz)) < 0.0005
    noise = 1.4826 * np.median(np.abs(dz - np.median(dz)))
    assert 0.0007 < noise < 0.003  # ~1-2 mm at ~0.5 m
    clean, _, _, _ = render_depth_ir(s, R, T, bg, None, None, np.random.default_rng(1),
                                     NoiseParams(depth_noise=0, depth_holes=0, ir_noise=0))
    exact = np.where(np.isfinite(bg.depth), np.rint(bg.depth * 1000), 0)
    ok = clean > 0
    assert np.abs(clean[ok] - exact[ok]).max() <= 0.5
    assert ir.dtype == np.uint16 and 500 < np.median(ir[on_pad]) < 8000


def test_colour_and_mask_and_shadow(setup):
    calib, scene, markers = setup
    cam = calib["2"]
    s = SensorModel.build(cam.color)
    bg = scene_background(scene, s, cam.R, cam.T)
    ball = _ball(np.array([0.0, 0.0, -0.03]))
    img, mask = render_color(s, cam.R, cam.T, bg, ball, hand_shadow_maps(ball.verts, ball.faces), None,
                             np.random.default_rng(0))
    assert img.dtype == np.uint8 and img.shape == (s.intr.height, s.intr.width, 3)
    ref = project_points(ball.verts, cam.R, cam.T, cam.color)
    c = ref.mean(axis=0)
    ys, xs = np.nonzero(mask)
    assert abs(xs.mean() - c[0]) < 1.0 and abs(ys.mean() - c[1]) < 1.0
    plain, _ = render_color(s, cam.R, cam.T, bg, None, ShadowMaps(), None, np.random.default_rng(0))
    shadowed, _ = render_color(s, cam.R, cam.T, bg, None, hand_shadow_maps(ball.verts, ball.faces), None,
                               np.random.default_rng(0))
    assert (plain.astype(int) - shadowed.astype(int)).sum() > 1000  # the ball's shadow darkens the pad
    assert (shadowed.astype(int) <= plain.astype(int) + 1).all()
