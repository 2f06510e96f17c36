import numpy as np
import pytest

from egopressure.hand.model import mirror_axis_angle
from egopressure.init.crops import CropWindow
from egopressure.init.hamer import HandRegressor, camera_to_crop, crop_to_camera, weak_perspective_keypoints

K = dict(fx=320.0, fy=321.0, cx=319.5, cy=179.0)


def test_crop_camera_round_trip_and_formula():
    win = CropWindow.around_box(np.array([400.0, 100.0, 520.0, 190.0]), 1.3)
    t = np.array([0.03, -0.02, 0.48])
    cam = camera_to_crop(t, win, **K)
    np.testing.assert_allclose(crop_to_camera(cam, win, **K), t, atol=1e-12)
    s, tx, ty = cam
    # tz = 2 f / (box_size * s)
    assert np.isclose(2 * K["fx"] / (win.side * s), t[2])


def test_weak_perspective_matches_full_projection_near_centre():
    # A point at the model origin projects to the crop centre shifted by s * tx / 2 (normalised units).
    cam = np.array([8.0, 0.01, -0.02])
    kp = weak_perspective_keypoints(np.zeros((21, 3)), cam)
    np.testing.assert_allclose(kp[0], 0.5 * 8.0 * np.array([0.01, -0.02]), rtol=1e-9)


def test_crop_to_camera_places_hand_on_its_pixels():
    # The MANO origin projected with the real camera lands where the crop camera puts it.
    win = CropWindow.around_box(np.array([100.0, 80.0, 220.0, 200.0]), 1.3)
    cam = np.array([9.0, 0.004, -0.006])
    t = crop_to_camera(cam, win, **K)
    u = K["fx"] * t[0] / t[2] + K["cx"]
    v = K["fy"] * t[1] / t[2] + K["cy"]
    norm = weak_perspective_keypoints(np.zeros((21, 3)), cam)[0]
    np.testing.assert_allclose([u, v], win.from_norm(norm), atol=0.05)


def test_left_hand_is_the_mirrored_right_answer(tiny_onnx):
    reg = HandRegressor(tiny_onnx["pose_regressor"])
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (200, 300, 3), dtype=np.uint8)
    # A window centred on the image so that mirroring the image mirrors the crop.
    win = CropWindow(50, 0, 200)
    mirrored = np.ascontiguousarray(img[:, ::-1])
    right = reg.predict(img, win, "right", 300.0, 300.0, 149.5, 99.5)
    left = reg.predict(mirrored, win, "left", 300.0, 300.0, 149.5, 99.5)
    # The left-hand crop of the mirrored image is the right-hand crop of the image.
    np.testing.assert_allclose(left.global_orient, mirror_axis_angle(right.global_orient), atol=1e-5)
    np.testing.assert_allclose(left.hand_pose, mirror_axis_angle(right.hand_pose), atol=1e-5)
    np.testing.assert_allclose(left.betas, right.betas, atol=1e-6)
    np.testing.assert_allclose(left.keypoints_2d[:, 0], 299.0 - right.keypoints_2d[:, 0], atol=1e-3)
    np.testing.assert_allclose(left.keypoints_2d[:, 1], right.keypoints_2d[:, 1], atol=1e-4)
    # Mirrored camera: x translation negated about the (centred) principal point.
    np.testing.assert_allclose(left.transl * [-1, 1, 1], right.transl, atol=1e-6)
    assert left.side == "left" and right.side == "right"
    with pytest.raises(ValueError, match="side"):
        reg.predict(img, win, "both", 300.0, 300.0, 149.5, 99.5)


def test_regressor_reports_missing_outputs(tiny_onnx):
    with pytest.raises(ValueError, match="lack"):
        HandRegressor(tiny_onnx["pose_regressor"], output_names={"pred_cam": "cam"})
