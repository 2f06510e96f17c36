import math

import numpy as np
import pytest
import torch

from egopressure.learn.metrics import PressureMetrics, UVPressureMetrics, contact_iou, volumetric_iou

# Four 2 x 2 frames (kPa), threshold 1.0 kPa:
#  A: contact overlap 1 of union 2;  B: gt-only contact (a temporal miss);
#  C: empty in both;                 D: pred 0.8 kPa, below the threshold.
PRED = np.array([
    [[3.0, 2.0], [0.0, 0.0]],
    [[0.0, 0.0], [0.0, 0.0]],
    [[0.0, 0.0], [0.0, 0.0]],
    [[0.8, 0.0], [0.0, 0.0]],
])
GT = np.array([
    [[2.0, 0.0], [0.0, 0.0]],
    [[0.0, 0.0], [0.0, 5.0]],
    [[0.0, 0.0], [0.0, 0.0]],
    [[0.0, 0.0], [0.0, 0.0]],
])


def test_hand_computed_values():
    m = PressureMetrics()
    m.update(PRED, GT)
    out = m.compute()
    assert out["contact_iou"] == pytest.approx(1 / 3)          # I = 1, U = 3
    assert out["volumetric_iou"] == pytest.approx(2 / 10.8)    # min 2, max 5 + 5 + 0.8
    assert out["mae_kpa"] == pytest.approx((1 + 2 + 5 + 0.8) / 16)
    assert out["temporal_accuracy"] == pytest.approx(3 / 4)


def test_accumulated_iou_is_not_the_mean_of_per_frame_ious():
    per_frame = [contact_iou(PRED[i], GT[i]) for i in range(2)]  # A: 0.5, B: 0.0
    assert np.mean(per_frame) == pytest.approx(0.25)
    assert contact_iou(PRED, GT) == pytest.approx(1 / 3)
    assert contact_iou(PRED, GT) != pytest.approx(np.nanmean([contact_iou(p, g) for p, g in zip(PRED, GT)]))


def test_batches_accumulate_like_one_set_and_torch_equals_numpy():
    one = PressureMetrics()
    one.update(PRED, GT)
    split = PressureMetrics()
    split.update(torch.from_numpy(PRED[:1]).float(), torch.from_numpy(GT[:1]).float())
    split.update(PRED[1:3], GT[1:3])
    split.update(PRED[3], GT[3])  # a single (H, W) frame
    a, b = one.compute(), split.compute()
    assert a.keys() == b.keys()
    for k in a:
        assert b[k] == pytest.approx(a[k], rel=1e-6)


def test_merge_adds_sums():
    a, b, whole = PressureMetrics(), PressureMetrics(), PressureMetrics()
    a.update(PRED[:2], GT[:2])
    b.update(PRED[2:], GT[2:])
    whole.update(PRED, GT)
    a.merge(b)
    assert a.compute() == pytest.approx(whole.compute())


def test_threshold_is_strict_and_configurable():
    pred = np.array([[[1.0, 0.6]]])
    gt = np.array([[[1.0, 0.6]]])
    assert math.isnan(contact_iou(pred, gt))                       # 1.0 is not > 1.0
    assert contact_iou(pred, gt, contact_threshold_kpa=0.5) == 1.0  # both pixels are contact at 0.5


def test_empty_frames_and_all_empty_set():
    m = PressureMetrics()
    zeros = np.zeros((3, 4, 5))
    m.update(zeros, zeros)
    out = m.compute()
    assert math.isnan(out["contact_iou"]) and math.isnan(out["volumetric_iou"])
    assert out["mae_kpa"] == 0.0
    assert out["temporal_accuracy"] == 1.0
    # empty frames add nothing to the IoUs but count in MAE and temporal accuracy
    m.update(PRED, GT)
    out = m.compute()
    assert out["contact_iou"] == pytest.approx(1 / 3)
    assert out["volumetric_iou"] == pytest.approx(2 / 10.8)
    assert out["mae_kpa"] == pytest.approx(8.8 / (16 + 60))
    assert out["temporal_accuracy"] == pytest.approx(6 / 7)


def test_nothing_seen_is_nan():
    assert all(math.isnan(v) for v in PressureMetrics().compute().values())


def test_negative_prediction_is_clipped_for_volume_only():
    pred = np.array([[[-2.0, 4.0]]])
    gt = np.array([[[1.5, 2.0]]])
    m = PressureMetrics()
    m.update(pred, gt)
    out = m.compute()
    assert out["volumetric_iou"] == pytest.approx((0 + 2) / (1.5 + 4))
    assert out["mae_kpa"] == pytest.approx((3.5 + 2) / 2)


def test_valid_mask_excludes_pixels():
    valid = np.array([[True, False], [True, True]])  # drops pixel (0, 1): A's false positive
    m = PressureMetrics()
    m.update(PRED, GT, valid)
    out = m.compute()
    assert out["contact_iou"] == pytest.approx(1 / 2)
    assert out["volumetric_iou"] == pytest.approx(2 / 8.8)
    assert out["mae_kpa"] == pytest.approx((1 + 5 + 0.8) / 12)


def test_uv_metrics_use_valid_texels():
    valid = np.array([[True, False], [True, True]])
    uv = UVPressureMetrics(valid_texels=valid)
    uv.update(PRED, GT)
    out = uv.compute()
    assert set(out) == {"uv_contact_iou", "uv_volumetric_iou"}
    assert out["uv_contact_iou"] == pytest.approx(1 / 2)
    assert out["uv_volumetric_iou"] == pytest.approx(2 / 8.8)
    assert uv.compute_all()["uv_mae_kpa"] == pytest.approx(6.8 / 12)


def test_volumetric_iou_function():
    assert volumetric_iou(PRED, GT) == pytest.approx(2 / 10.8)


def test_bad_input_names_the_field():
    m = PressureMetrics()
    with pytest.raises(ValueError, match="pred_kpa"):
        m.update(np.zeros((2, 3, 4)), np.zeros((2, 3, 5)))
    with pytest.raises(ValueError, match="gt_kpa"):
        m.update(np.zeros((2, 3, 4)), np.full((2, 3, 4), np.nan))
    with pytest.raises(ValueError, match="valid"):
        m.update(np.zeros((2, 3, 4)), np.zeros((2, 3, 4)), np.ones((3, 5), bool))
