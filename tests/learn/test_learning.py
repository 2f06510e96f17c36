"""Training learns: on tiny learnable datasets (tests/learn/conftest.py) the
training loss falls and the trained model beats the untrained one on held-out
samples, for PressureVisionNet, PressureFormer and the HaMeR-style pose
regressor's fine-tuning.

Each test compares one seeded model before and after training:

- loss: the mean of the last 10 optimizer steps' losses is below 0.8 x the
  mean of the first 10 (`LOSS_DROP`);
- held-out: the metric the project reports (contact IoU and MAE from
  `egopressure.learn.metrics`; MPJPE / PA-MPJPE from `egopressure.learn.pose`)
  on samples (frames) the training never saw, with margins that an untrained
  or a not-updated model cannot reach (checked by training with lr = 0: every
  assertion on learning then fails).

CPU, 1 torch thread, fixed seeds: the same numbers on every run of one
machine. Each test takes < 15 s on the 2-core development machine.
"""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from egopressure.learn.datasets import DatasetConfig
from egopressure.learn.experiment import ExperimentConfig, LossConfig, ModelSpec, build_experiment_model, make_loss_fn
from egopressure.learn.metrics import PressureMetrics, UVPressureMetrics
from egopressure.learn.models import (
    PressureFormerLoss,
    build_model,
    contact_class_weights,
    pressure_former_predict_uv,
    pressure_vision_predict,
    synthetic_uv_layout,
)
from egopressure.learn.train import TrainConfig, evaluate, fit
from egopressure.progress import RecordingProgress

from .conftest import DiskPressureDataset, TiltedHandDataset

LR = 1e-3
"""Adam learning rate of the pressure models (the paper's)."""

LOSS_DROP = 0.8
"""The last 10 steps' mean loss must be below this fraction of the first 10's."""


@pytest.fixture(autouse=True)
def one_thread():
    """1 torch thread (the fastest on the shared 2-core machine, and the same
    reduction order every run); restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _train_config(steps: int, lr: float) -> TrainConfig:
    return TrainConfig(epochs=1000, max_steps=steps, lr=lr, lr_after=lr, seed=0, device="cpu",
                       checkpoint_every_steps=10 ** 9)


def _assert_loss_falls(losses: list[float], steps: int) -> None:
    assert len(losses) == steps
    first, last = float(np.mean(losses[:10])), float(np.mean(losses[-10:]))
    assert last < LOSS_DROP * first, f"training loss did not fall: first 10 steps {first:.4f}, last 10 {last:.4f}"


def test_pressure_vision_net_learns_pressure_from_the_image():
    steps = 30
    cfg = ExperimentConfig(
        model=ModelSpec(name="pressure_vision_net", preset="light",
                        overrides={"decoder_pyramid_channels": 32, "decoder_segmentation_channels": 32}),
        data=DatasetConfig(keypoints="none"), loss=LossConfig(contact_class_weight=5.0),
        train=_train_config(steps, LR))
    torch.manual_seed(0)
    model = build_experiment_model(cfg)
    held_out = DataLoader(DiskPressureDataset(16, first=10_000), batch_size=8)
    before = evaluate(model, held_out, PressureMetrics(), pressure_vision_predict)

    progress = RecordingProgress()
    train = DataLoader(DiskPressureDataset(64), batch_size=4, shuffle=True)
    result = fit(model, train, None, make_loss_fn(cfg), cfg.train, None, progress)
    assert result.step == steps
    _assert_loss_falls(progress.series("train/loss"), steps)

    after = evaluate(model, held_out, PressureMetrics(), pressure_vision_predict)
    # untrained: contact IoU ~0.07 (contact everywhere or nowhere useful), MAE ~17 kPa
    assert after["contact_iou"] > 0.5 and after["contact_iou"] > before["contact_iou"] + 0.3, (before, after)
    assert after["mae_kpa"] < 0.25 * before["mae_kpa"], (before, after)


def test_pressure_former_learns_uv_pressure_from_the_hand():
    steps, uv_size = 30, 32
    layout = synthetic_uv_layout()
    torch.manual_seed(0)
    model = build_model("pressure_former", "tiny", uv_layout=layout, backbone_depth=1, backbone_image_size=(32, 32),
                        decoder_depth=1, decoder_dim=64, decoder_mlp_dim=128, uv_size=uv_size)
    held_out = DataLoader(TiltedHandDataset(16, layout, uv_size, first=10_000), batch_size=8)
    before = evaluate(model, held_out, UVPressureMetrics(), pressure_former_predict_uv)

    progress = RecordingProgress()
    train = DataLoader(TiltedHandDataset(64, layout, uv_size), batch_size=4, shuffle=True)
    loss_fn = PressureFormerLoss(class_weights=contact_class_weights(3.0))
    result = fit(model, train, None, loss_fn, _train_config(steps, LR), None, progress)
    assert result.step == steps
    _assert_loss_falls(progress.series("train/loss"), steps)
    assert progress.series("train/coarse_uv_pressure_loss")  # the loss is L_c, reported per part

    after = evaluate(model, held_out, UVPressureMetrics(), pressure_former_predict_uv)
    # untrained: UV contact IoU ~0.14 (~ the contact fraction of the valid texels)
    assert after["uv_contact_iou"] > 0.7 and after["uv_contact_iou"] > before["uv_contact_iou"] + 0.4, (before, after)
    assert after["uv_volumetric_iou"] > before["uv_volumetric_iou"] + 0.3, (before, after)


def test_pose_finetuning_lowers_held_out_mpjpe(store):
    """Fine-tuning (`finetune_pose_regressor`) on the annotated frames of the
    first two thirds of the sequence lowers MPJPE and PA-MPJPE on the frames
    of the last third (every camera), against the same net before."""
    from egopressure.init.training.nets import InitNet
    from egopressure.io.release_schema import read_shape_annotation
    from egopressure.learn.pose import RegressorSettings, annotated_pose_views, evaluate_pose_regressor, \
        finetune_pose_regressor

    _, seq = store
    annotated = np.flatnonzero(read_shape_annotation(seq.shape.path).has_annotation)
    cut = annotated[len(annotated) * 2 // 3]
    train_views = annotated_pose_views([seq], frames=annotated[annotated < cut])
    test_views = annotated_pose_views([seq], frames=annotated[annotated >= cut])
    assert len(train_views) >= 20 and len(test_views) >= 10
    steps = 20
    torch.manual_seed(0)
    net = InitNet(0.25)
    before = evaluate_pose_regressor(net, test_views)
    progress = RecordingProgress()
    tuned = finetune_pose_regressor(net, train_views, RegressorSettings(finetune_steps=steps, batch=4,
                                                                        finetune_lr=2e-3), progress)
    _assert_loss_falls(progress.series("finetune/loss"), steps)
    after = evaluate_pose_regressor(tuned, test_views)
    # untrained: MPJPE ~150 mm, PA-MPJPE ~34 mm; 20 steps: ~80 mm, ~15 mm
    assert after["mpjpe_mm"] < 0.75 * before["mpjpe_mm"], (before, after)
    assert after["pa_mpjpe_mm"] < 0.75 * before["pa_mpjpe_mm"], (before, after)
    assert evaluate_pose_regressor(net, test_views) == before  # the original is untouched
