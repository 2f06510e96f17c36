"""MediaPipe backend: the runner on a stand-in model with MediaPipe's output
layout (shapes, determinism, crop geometry), the fitting math on synthetic
keypoints (test_keypoint_fit.py), and the converted model when `make models`
has built it."""

from pathlib import Path

import numpy as np
import pytest
import torch

from egopressure.init.crops import CropWindow
from egopressure.init.mediapipe import INPUT_SIZE, HandLandmarker, rotated_crop_matrix

CONVERTED = Path(__file__).resolve().parents[2] / "models" / "hand_landmark_full.onnx"


class _FakeLandmarks(torch.nn.Module):
    """Outputs in MediaPipe's layout: the 21 landmarks at the centroid of the
    crop's red channel (so the answer moves with the image), presence, handedness, world."""

    def forward(self, x):
        r = x[:, 0]
        g = torch.arange(INPUT_SIZE, dtype=x.dtype)
        w = r / r.sum((1, 2), keepdim=True)
        cx = (w.sum(1) * g).sum(-1)
        cy = (w.sum(2) * g).sum(-1)
        lm = torch.stack([cx, cy, cx * 0], -1).unsqueeze(1).repeat(1, 21, 1).reshape(1, 63)
        return lm, r.mean().view(1, 1), r.std().view(1, 1), lm * 1e-3


@pytest.fixture(scope="module")
def fake_model(tmp_path_factory):
    p = tmp_path_factory.mktemp("mp") / "fake_landmarks.onnx"
    torch.onnx.export(_FakeLandmarks(), (torch.rand(1, 3, INPUT_SIZE, INPUT_SIZE),), str(p), input_names=["input_1"],
                      output_names=["Identity", "Identity_1", "Identity_2", "Identity_3"], opset_version=17,
                      dynamo=False)
    return p


def test_rotated_crop_matrix_centres_and_rotates():
    M = rotated_crop_matrix(np.array([50.0, 60.0]), 100.0, 0.0)
    np.testing.assert_allclose(M @ [50.0, 60.0, 1.0], [(INPUT_SIZE - 1) / 2] * 2)
    d = np.array([1.0, 0.0])  # pointing right in the image
    M = rotated_crop_matrix(np.array([50.0, 60.0]), 100.0, np.arctan2(d[0], -d[1]))
    v = M[:, :2] @ d
    assert v[1] < 0 and abs(v[0]) < 1e-9  # -> up in the crop


def test_landmarker_maps_back_to_image_and_is_deterministic(fake_model):
    lm = HandLandmarker(fake_model, two_pass=True)
    img = np.zeros((200, 300, 3), np.uint8)
    img[90:110, 140:160, 2] = 255  # a red square (BGR) centred at (149.5, 99.5)
    win = CropWindow.around_box(np.array([120.0, 70.0, 180.0, 130.0]), 1.3)
    a = lm.predict(img, win)
    b = lm.predict(img, win)
    assert a.keypoints_2d.shape == (21, 2) and a.world.shape == (21, 3)
    np.testing.assert_array_equal(a.keypoints_2d, b.keypoints_2d)
    np.testing.assert_allclose(a.keypoints_2d[0], [149.5, 99.5], atol=0.6)
    assert 0.0 < a.presence < 1.0


def test_landmarker_rejects_other_models(tmp_path):
    p = tmp_path / "other.onnx"
    torch.onnx.export(torch.nn.Conv2d(3, 2, 3), (torch.rand(1, 3, 8, 8),), str(p), opset_version=17, dynamo=False)
    with pytest.raises(ValueError, match="MediaPipe"):
        HandLandmarker(p)


@pytest.mark.skipif(not CONVERTED.is_file(), reason="models/hand_landmark_full.onnx not built (run `make models`)")
def test_converted_mediapipe_model_shapes():
    lm = HandLandmarker(CONVERTED)
    img = np.random.default_rng(0).integers(0, 255, (360, 640, 3), dtype=np.uint8)
    r = lm.predict(img, CropWindow.around_box(np.array([250.0, 120.0, 370.0, 240.0]), 1.5))
    assert r.keypoints_2d.shape == (21, 2) and np.all(np.isfinite(r.keypoints_2d))
    assert 0.0 <= r.presence <= 1.0
