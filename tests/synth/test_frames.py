import numpy as np
import pytest
import trimesh

from egopressure.rig.camera import CAMERA_TOKENS, rt_to_matrix
from egopressure.rig.markers import default_marker_layout
from egopressure.synth.frames import FrameJob, RenderContext, frame_rng, mesh_layer, render_frame
from egopressure.synth.rig import make_rig_calibration, upright_look_at


@pytest.fixture(scope="module")
def ctx():
    calib = make_rig_calibration(0, color_scale=0.1, depth_scale=0.2)
    return RenderContext(calib, default_marker_layout().positions, seed=5, jpeg_quality=80)


def _job(k, lit=True, cams=CAMERA_TOKENS):
    m = trimesh.creation.icosphere(2, radius=0.03)
    V = np.asarray(m.vertices) + [0, 0, -0.04]
    R, T = upright_look_at(np.array([0.0, 0.3, -0.42]), np.zeros(3))
    return FrameJob(0, k, "green", V, np.asarray(m.faces), np.full((len(V), 3), 0.4, np.float32),
                    np.full(len(V), 0.6, np.float32), np.zeros((0, 3)), np.zeros((0, 3), np.int64),
                    rt_to_matrix(R, T), lit, cams)


def test_render_frame_gives_every_recorded_camera(ctx):
    out = render_frame(ctx, _job(3, cams=("d", "2", "5")))
    assert set(out) == {"d", "2", "5"}
    f = out["2"]
    c = ctx.calibration["2"]
    assert f.jpeg[:2] == b"\xff\xd8"
    assert f.depth_mm.shape == (c.depth.height, c.depth.width) and f.depth_mm.dtype == np.uint16
    assert f.ir.dtype == np.uint16 and f.markers_visible.shape == (9,) and f.markers_visible.any()
    mask = np.unpackbits(f.mask_packed, axis=1, count=c.color.width).astype(bool)
    assert mask.shape == (c.color.height, c.color.width) and mask.sum() > 20
    off = render_frame(ctx, _job(3, lit=False, cams=("2",)))["2"]
    assert not off.markers_visible.any() and off.ir.max() < 65535


def test_output_depends_on_the_frame_not_on_the_order(ctx):
    a = render_frame(ctx, _job(7))
    render_frame(ctx, _job(8))
    b = render_frame(ctx, _job(7))
    fresh = RenderContext(ctx.calibration, ctx.marker_positions, seed=5, jpeg_quality=80)
    c = render_frame(fresh, _job(7))
    for t in CAMERA_TOKENS:
        assert a[t].jpeg == b[t].jpeg == c[t].jpeg
        assert np.array_equal(a[t].depth_mm, c[t].depth_mm) and np.array_equal(a[t].ir, c[t].ir)
    other = render_frame(ctx, _job(8))
    assert other["1"].jpeg != a["1"].jpeg  # noise differs per trigger


def test_frame_rng_is_keyed_by_identity():
    x = frame_rng(1, 2, "d", 3, 0).random()
    assert x == frame_rng(1, 2, "d", 3, 0).random()
    assert x != frame_rng(1, 2, "1", 3, 0).random() and x != frame_rng(1, 2, "d", 4, 0).random()


def test_mesh_layer_marks_hand_faces_and_culls_only_with_a_sleeve():
    j = _job(0)
    m = mesh_layer(j)
    assert m.is_hand.all() and not np.any(m.cull)
