import numpy as np
import pytest

from egopressure.rig.camera import STATIC_TOKENS, RigCalibration, project_points
from egopressure.synth.rig import WORKSPACE_CENTRE, SensorModel, make_rig_calibration, upright_look_at


@pytest.fixture(scope="module")
def calib():
    return make_rig_calibration(3)


def test_default_resolutions_and_fields_of_view(calib):
    static, ego = calib["1"].color, calib["d"].color
    assert (static.width, static.height) == (640, 360)
    assert (ego.width, ego.height) == (480, 270)
    for c in (static, ego):
        hfov = 2 * np.degrees(np.arctan(c.width / 2 / c.fx))
        assert 88 < hfov < 92
    d = calib["1"].depth
    assert (d.width, d.height) == (320, 288)
    assert 248 < d.fx < 256
    assert np.any(calib["1"].color.dist != 0) and np.any(d.dist != 0)


def test_static_cameras_on_upper_hemisphere_looking_at_workspace(calib):
    elevations = []
    for t in STATIC_TOKENS:
        c = calib[t]
        centre = c.center
        assert 0.4 <= np.linalg.norm(centre) <= 0.65
        assert centre[2] < 0
        el = np.degrees(np.arcsin(-centre[2] / np.linalg.norm(centre)))
        elevations.append(el)
        uv = project_points(WORKSPACE_CENTRE[None], c.R, c.T, c.color)[0]
        assert abs(uv[0] - c.color.width / 2) < 0.15 * c.color.width
        assert abs(uv[1] - c.color.height / 2) < 0.15 * c.color.height
        # Upright: a point 5 cm above the pad appears above (smaller v) the pad centre.
        up = project_points(np.array([[0, 0, -0.05], [0, 0, 0]]), c.R, c.T, c.color)
        assert up[0, 1] < up[1, 1]
    assert max(elevations) < 75 and min(elevations) > 25
    azimuths = [np.degrees(np.arctan2(calib[t].center[1], calib[t].center[0])) for t in STATIC_TOKENS]
    assert np.ptp(azimuths) > 250  # spread around the pad


def test_depth_sensor_offset_from_colour(calib):
    for t in ("d", *STATIC_TOKENS):
        d2c = calib[t].depth_to_color
        assert 0.030 < np.linalg.norm(d2c[:3, 3]) < 0.035
        angle = np.degrees(np.arccos((np.trace(d2c[:3, :3]) - 1) / 2))
        assert 4 < angle < 8


def test_calibration_round_trips_through_release_json(calib):
    k4a = {t: calib[t].to_k4a_json() for t in calib.cameras}
    back = RigCalibration.from_release_json(calib.to_release_json(), k4a)
    for t in calib.cameras:
        assert back[t].color == calib[t].color
        np.testing.assert_allclose(back[t].depth.K, calib[t].depth.K, atol=1e-9)
        np.testing.assert_allclose(back[t].depth_to_color, calib[t].depth_to_color, atol=1e-12)


def test_same_seed_same_rig_different_seed_different_rig():
    a, b, c = make_rig_calibration(1), make_rig_calibration(1), make_rig_calibration(2)
    assert a.to_release_json() == b.to_release_json()
    assert a.to_release_json() != c.to_release_json()


def test_sampling_map_is_the_undistorted_pixel_grid(calib):
    s = SensorModel.build(calib["2"].depth)
    P = s.rays.reshape(-1, 3) * 0.7
    uv = project_points(P, np.eye(3), np.zeros(3), s.intr)
    H, W = s.size
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(uv, np.stack([u, v], -1).reshape(-1, 2), atol=1e-6)
    _, d = s.project(P)
    np.testing.assert_allclose(d, uv, atol=1e-9)
    np.testing.assert_allclose(s.ideal_to_distorted(s.ideal.reshape(-1, 2)), uv, atol=1e-6)


def test_upright_look_at_roll():
    R, T = upright_look_at(np.array([0.0, 0.4, -0.4]), np.zeros(3))
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert R[0, 0] > 0.99  # the participant sees world x to the right
    R2, _ = upright_look_at(np.array([0.0, 0.4, -0.4]), np.zeros(3), roll_rad=np.pi)
    np.testing.assert_allclose(R2[:2], -R[:2], atol=1e-12)
