import numpy as np
import pytest

from egopressure.init.sam import SamSegmenter, apply_coords, encode_prompts, preprocess_shape, sam_preprocess


def test_preprocess_shape_long_side():
    assert preprocess_shape(360, 640, 1024) == (576, 1024)
    assert preprocess_shape(1440, 2560, 1024) == (576, 1024)
    assert preprocess_shape(150, 150, 128) == (128, 128)
    assert preprocess_shape(101, 50, 64) == (64, 32)  # 50 * 64 / 101 = 31.68 -> 32


def test_box_and_point_prompt_hand_computed():
    # 360 x 640 image, long side 1024: scale 1.6 in both axes.
    coords, labels = encode_prompts((360, 640), 1024, box=np.array([100.0, 50.0, 300.0, 250.0]),
                                    points=np.array([[200.0, 120.0]]), labels=np.array([1]))
    np.testing.assert_allclose(coords, [[[320.0, 192.0], [160.0, 80.0], [480.0, 400.0]]])
    np.testing.assert_array_equal(labels, [[1.0, 2.0, 3.0]])
    assert coords.dtype == np.float32 and labels.dtype == np.float32
    assert coords.shape == (1, 3, 2) and labels.shape == (1, 3)


def test_point_only_prompt_gets_padding_point():
    coords, labels = encode_prompts((100, 50), 64, points=np.array([[10.0, 20.0], [40.0, 90.0]]),
                                    labels=np.array([1, 0]))
    # new size (64, 32): x * 32 / 50, y * 64 / 100; then the (0, 0) / -1 padding point.
    np.testing.assert_allclose(coords, [[[6.4, 12.8], [25.6, 57.6], [0.0, 0.0]]], rtol=1e-6)
    np.testing.assert_array_equal(labels, [[1.0, 0.0, -1.0]])


def test_box_only_prompt_has_no_padding():
    coords, labels = encode_prompts((128, 128), 128, box=np.array([1.0, 2.0, 3.0, 4.0]))
    np.testing.assert_allclose(coords, [[[1.0, 2.0], [3.0, 4.0]]])
    np.testing.assert_array_equal(labels, [[2.0, 3.0]])


def test_prompt_errors_name_the_field():
    with pytest.raises(ValueError, match="labels"):
        encode_prompts((10, 10), 16, points=np.zeros((2, 2)), labels=np.zeros(1))
    with pytest.raises(ValueError, match="box"):
        encode_prompts((10, 10), 16, box=np.array([0.0, 0.0, np.nan, 1.0]))


def test_apply_coords_matches_resized_pixels():
    c = apply_coords(np.array([[639.0, 359.0]]), (360, 640), 1024)
    np.testing.assert_allclose(c, [[639.0 * 1.6, 359.0 * 1.6]])


def test_sam_preprocess_normalises_and_pads():
    rgb = np.full((50, 100, 3), (123.675, 116.28, 103.53), np.float32).round().astype(np.uint8)
    x = sam_preprocess(rgb, 64)
    assert x.shape == (1, 3, 64, 64)
    assert np.abs(x[0, :, :32]).max() < 0.02  # the mean colour -> ~0
    assert np.all(x[0, :, 32:] == 0)  # zero padding below the resized 32 x 64 image


def test_segmenter_runs_sam_format_onnx(tiny_onnx):
    seg = SamSegmenter(tiny_onnx["segmenter_encoder"], tiny_onnx["segmenter_decoder"])
    assert seg.input_size == 128 and seg.mask_input_size == 64
    img = np.random.default_rng(0).integers(0, 255, (90, 70, 3), dtype=np.uint8)
    r1 = seg.segment(img, box=np.array([10.0, 10.0, 60.0, 80.0]), points=np.array([[30.0, 40.0]]), labels=[1])
    r2 = seg.segment(img, box=np.array([10.0, 10.0, 60.0, 80.0]), points=np.array([[30.0, 40.0]]), labels=[1])
    assert r1.mask.shape == (90, 70) and r1.logits.shape == (90, 70) and r1.mask.dtype == bool
    np.testing.assert_array_equal(r1.logits, r2.logits)  # deterministic
    assert 0.0 <= r1.score <= 1.0


def test_segmenter_rejects_non_sam_decoder(tiny_onnx):
    with pytest.raises(ValueError, match="SAM-format"):
        SamSegmenter(tiny_onnx["segmenter_encoder"], tiny_onnx["pose_regressor"])
