import numpy as np
import pytest
import torch

from egopressure.hand.lbs import HandLayer
from egopressure.hand.synthetic import synthetic_hand
from egopressure.rig.pad import GRID_COLS, GRID_ROWS, NOISE_FLOOR_KPA, counts_to_kpa
from egopressure.synth.contact import (
    HandRig, PadSensor, UVPressureSampler, deform_on_pad, penetration, place_hand, pressure_grid_kpa, total_force_n,
)
from egopressure.synth.motion import build_trajectory, gesture


@pytest.fixture(scope="module")
def hand():
    return HandRig(synthetic_hand("right"), np.zeros(10))


@pytest.fixture(scope="module")
def press(hand):
    spec = gesture("press_palm_and_fingers_high")
    traj = build_trajectory(spec, "right", 2.0, 1, np.random.default_rng(0), pose_noise=0.0)
    t = np.linspace(0, 2, 61)
    s = traj.sample(t)
    return s, place_hand(hand, s, spec.anchor)


def test_placement_reaches_the_intended_depth_and_no_deeper(press):
    s, hp = press
    pen = penetration(hp.vertices).max(axis=1)
    contact = s.depth > 0
    np.testing.assert_allclose(pen[contact], s.depth[contact], atol=1e-9)
    from egopressure.synth.scene import over_device

    v = hp.vertices[~contact]
    lowest = np.where(over_device(v[..., :2]), v[..., 2], -np.inf).max(axis=1)
    np.testing.assert_allclose(lowest, s.depth[~contact], atol=1e-9)  # hovering at the planned height


def test_deformation_flattens_onto_the_pad_along_normals(press):
    _, hp = press
    k = int(np.argmax(penetration(hp.vertices).max(axis=1)))
    v, n = hp.vertices[k], hp.normals[k]
    s = deform_on_pad(v, n)
    vd = v + s[:, None] * n
    was = penetration(v) > 0
    assert was.sum() > 20
    assert penetration(vd).max() < 5e-5
    np.testing.assert_allclose(vd[was & (n[:, 2] > 0.05), 2], 0.0, atol=1e-12)
    assert np.all(s <= 0) and (s < 0).sum() > was.sum()  # the falloff moves neighbours too
    far = np.linalg.norm(v[:, None] - v[None, was], axis=2).min(axis=1) > 0.0061
    assert np.all(s[far] == 0)


def test_annotation_form_reproduces_the_deformed_mesh(hand, press):
    _, hp = press
    k = int(np.argmax(penetration(hp.vertices).max(axis=1)))
    s = deform_on_pad(hp.vertices[k], hp.normals[k])
    out = HandLayer(hand.model)(torch.as_tensor(hand.betas[None]), torch.as_tensor(hp.full_pose[k:k + 1]),
                                transl=torch.as_tensor(hp.transl[k:k + 1]), displacement=torch.as_tensor(s[None]))
    np.testing.assert_allclose(out.vertices[0].numpy(), hp.vertices[k] + s[:, None] * hp.normals[k], atol=1e-9)


def test_pressure_only_in_contact_and_force_grows_with_depth(hand, press):
    s, hp = press
    kpa = np.stack([pressure_grid_kpa(v, hand.faces) for v in hp.vertices])
    assert kpa.shape == (61, GRID_ROWS, GRID_COLS)
    force = total_force_n(kpa)
    assert np.all(force[s.depth <= 0] == 0)
    assert np.all(force[s.depth > 0.0005] > 0)
    order = np.argsort(s.depth)
    d, f = s.depth[order], force[order]
    rising = d > 0
    assert np.all(np.diff(f[rising]) >= -0.05 * f[rising].max())  # ~monotonic in depth
    assert np.corrcoef(d[rising], f[rising])[0, 1] > 0.95
    assert 20 < force.max() < 200  # a high palm-and-fingers press: tens of newtons


def test_uv_pressure_where_the_hand_touches(hand, press):
    s, hp = press
    uv = UVPressureSampler(hand.model)
    assert 0.3 < uv.coverage < 0.95
    k = int(np.argmax(s.depth))
    v = hp.vertices[k]
    vd = v + deform_on_pad(v, hp.normals[k])[:, None] * hp.normals[k]
    grid = pressure_grid_kpa(v, hand.faces)
    m = uv.pressure_uv(vd, grid)
    assert m.shape == (224, 224) and m.max() > 5
    assert not m[~uv.texel_mask].any()
    pts = uv.surface_points(vd)
    on = m.reshape(-1)[np.flatnonzero(uv.texel_mask.reshape(-1))] > 0
    assert np.all(pts[on, 2] > -0.0003)  # only texels lying on the pad carry pressure
    assert not uv.pressure_uv(vd, np.zeros_like(grid)).any()


def test_pad_sensor_noise_stays_below_the_floor():
    rng = np.random.default_rng(0)
    kpa = np.zeros((GRID_ROWS, GRID_COLS), np.float32)
    kpa[40:50, 60:70] = 20.0
    c = PadSensor().read(kpa, rng)
    k = counts_to_kpa(c)
    assert c.dtype == np.float32 and np.all(c >= 0)
    outside = np.ones_like(kpa, bool)
    outside[40:50, 60:70] = False
    assert k[outside].max() < NOISE_FLOOR_KPA and (k[outside] > 0).sum() > 10
    np.testing.assert_allclose(k[~outside], 20.0, rtol=0.1)
