import numpy as np
import pytest

from egopressure.rig.camera import (CameraCalibration, Intrinsics, RigCalibration, key_to_token, look_at,
                                    project_points, rt_to_matrix, token_to_key, undistort_pixels)


def _intr(dist=(0.08, -0.03, 0.001, -0.002, 0.01, 0, 0, 0)):
    return Intrinsics(420.0, 421.0, 319.3, 181.2, 640, 360, np.array(dist))


def test_release_json_roundtrip_keeps_mm_convention():
    R, T = look_at(np.array([0.3, -0.2, -0.45]), np.zeros(3))
    d2c = rt_to_matrix(np.eye(3), [-0.032, 0.001, 0.003])
    cam = CameraCalibration("3", _intr(), Intrinsics(252, 252, 159.5, 143.5, 320, 288, np.zeros(8)), d2c,
                            rt_to_matrix(R, T), "SN3")
    block = cam.to_release_json()
    assert np.allclose(np.array(block["ModelViewMatrix"])[:3, 3], T * 1000)   # mm in the release
    assert np.allclose(np.array(block["DepthToColor"])[:3, 3], [-32, 1, 3])
    back = CameraCalibration.from_release_json("3", block, cam.to_k4a_json())
    assert back.color == cam.color and back.depth == cam.depth
    np.testing.assert_allclose(back.world_to_color, cam.world_to_color, atol=1e-12)
    np.testing.assert_allclose(back.depth_to_color, cam.depth_to_color, atol=1e-12)
    np.testing.assert_allclose(back.center, [0.3, -0.2, -0.45], atol=1e-12)


def test_missing_fields_are_named():
    with pytest.raises(ValueError, match="calibration field 'fx' is missing"):
        CameraCalibration.from_release_json("2", {"fy": 1})
    with pytest.raises(ValueError, match="rig calibration is missing camera"):
        RigCalibration({})


def test_look_at_is_an_opencv_camera_looking_at_the_target():
    eye, target = np.array([0.2, 0.3, -0.5]), np.array([0.0, 0.01, 0.0])
    R, T = look_at(eye, target)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    p = R @ target + T
    assert p[2] > 0 and np.allclose(p[:2], 0, atol=1e-12)   # target on the optical axis, in front
    # world "up" (-z, away from the pad) appears upwards (negative image y)
    q = R @ (target + np.array([0, 0, -0.05])) + T
    assert q[1] / q[2] < 0


def test_project_undistort_roundtrip():
    intr = _intr()
    pts = np.random.default_rng(0).uniform([-0.2, -0.1, 0.4], [0.2, 0.1, 0.8], (100, 3))
    uv = project_points(pts, np.eye(3), np.zeros(3), intr)
    ideal = project_points(pts, np.eye(3), np.zeros(3), intr.without_distortion())
    np.testing.assert_allclose(undistort_pixels(uv, intr), ideal, atol=1e-6)


def test_scaled_intrinsics_keep_pixel_centres():
    intr = _intr(dist=np.zeros(8))
    half = intr.scaled(0.5)
    p = np.array([[0.05, -0.02, 0.6]])
    uv, uv2 = project_points(p, np.eye(3), np.zeros(3), intr), project_points(p, np.eye(3), np.zeros(3), half)
    np.testing.assert_allclose((uv2 + 0.5), (uv + 0.5) * 0.5, atol=1e-9)
    assert (half.width, half.height) == (320, 180)


def test_token_keys():
    assert token_to_key("d") == "0" and key_to_token("0") == "d" and key_to_token("7") == "7"
    with pytest.raises(ValueError, match="unknown camera token"):
        token_to_key("9")


def test_project_points_accepts_strided_arrays():
    from egopressure.rig.camera import project_points

    intr = Intrinsics(500.0, 500.0, 320.0, 180.0, 640, 360)
    strided = np.zeros((2, 6))
    strided[:, ::2] = [[0.0, 0.0, 1.0], [0.1, -0.05, 2.0]]  # a non-contiguous view, as slicing gives
    uv = project_points(strided[:, ::2], np.eye(3)[:, ::-1][:, ::-1], np.zeros(3), intr)
    assert np.allclose(uv, [[320, 180], [345, 167.5]])
