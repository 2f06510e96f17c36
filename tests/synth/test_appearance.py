import numpy as np
import pytest

from egopressure.hand.synthetic import synthetic_hand
from egopressure.synth.appearance import SleeveBuilder, nail_vertices, skin_appearance
from egopressure.synth.raster import vertex_normals
from egopressure.synth.scene import over_device


@pytest.mark.parametrize("side", ["right", "left"])
def test_nails_are_on_the_five_fingertips(side):
    model = synthetic_hand(side)
    nail = nail_vertices(model)
    assert 20 <= nail.sum() <= 150
    v = model.v_template
    tips = v[model.tip_vertex_ids]
    d = np.linalg.norm(v[nail][:, None] - tips[None], axis=2)
    assert np.all(d.min(axis=1) < 0.014)
    assert len(np.unique(d.argmin(axis=1))) == 5  # every digit has a nail
    fingers = d.argmin(axis=1) > 0  # index..pinky (the thumb's nail is tilted toward the fingers)
    assert np.all(v[nail][fingers, 1] > -0.01)  # dorsal side (+y), never the palmar pads


def test_skin_albedo_tone_palm_and_nails():
    model = synthetic_hand("right")
    tone = np.array([0.44, 0.27, 0.18])
    app = skin_appearance(model, tone, np.random.default_rng(0))
    assert app.albedo.shape == (778, 3) and app.ir_albedo.shape == (778,)
    nail = nail_vertices(model)
    assert app.albedo[nail].mean() > app.albedo[~nail].mean()  # nails lighter
    n = vertex_normals(model.v_template, model.faces)
    palm, back = n[:, 1] < -0.8, n[:, 1] > 0.8
    assert app.albedo[palm & ~nail].mean() > app.albedo[back & ~nail].mean()
    np.testing.assert_allclose(np.median(app.albedo[back & ~nail], axis=0), tone, rtol=0.1)
    again = skin_appearance(model, tone, np.random.default_rng(0))
    assert np.array_equal(app.albedo, again.albedo)


def test_sleeve_starts_inside_the_wrist_and_rises_away():
    model = synthetic_hand("right")
    sb = SleeveBuilder(model)
    assert len(sb.loop) == 16
    # A hand lying palm-down on the pad: canonical -> world as in egopressure.synth.motion.
    from egopressure.synth.motion import base_orientation

    v = model.v_template @ base_orientation("right").T + [0, 0.09, -0.02]
    verts, faces = sb.build(v)
    assert verts.shape == (sb.num_vertices, 3) and faces.max() < len(verts)
    ring0 = verts[:16]
    wrist = v[sb.loop]
    assert np.linalg.norm(ring0.mean(0) - wrist.mean(0)) < 0.005
    assert np.all(np.linalg.norm(ring0 - ring0.mean(0), axis=1) < np.linalg.norm(wrist - wrist.mean(0), axis=1))
    end = verts[-1]
    assert end[1] > 0.2 and end[2] < -0.07  # toward the participant and up
    assert end[0] > 0.03  # the right elbow is out to the right
    assert not np.any(over_device(verts[:, :2]) & (verts[:, 2] > -0.0004))  # never sinks into the pad
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    axis_pt = np.repeat([p.mean(0) for p in np.split(verts[:-1], sb.rings)], 16, axis=0)
    tube = faces[:-16]
    outward = ((verts[tube[:, 0]] - axis_pt[tube[:, 0]]) * fn[:-16]).sum(1) > 0
    assert outward.mean() > 0.95
