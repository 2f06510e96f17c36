import math

import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader

from egopressure.learn.metrics import PressureMetrics, UVPressureMetrics
from egopressure.learn.models import (
    PressureFormerLoss,
    build_model,
    list_checkpoints,
    load_checkpoint,
    pressure_former_predict_uv,
    pressure_vision_loss,
    pressure_vision_predict,
    synthetic_uv_layout,
)
from egopressure.learn.train import TrainConfig, evaluate, fit, learning_rate
from egopressure.progress import RecordingProgress


class TinyPressureNet(nn.Module):
    """A two-conv force-class net with dropout (so training draws random numbers)."""

    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Dropout2d(0.2), nn.Conv2d(8, 9, 3, padding=1))

    def forward(self, image):
        return self.body(image)


class Killed(Exception):
    pass


class KillAt(RecordingProgress):
    """Dies (like a killed process) right after reporting step `at`."""

    def __init__(self, at):
        super().__init__()
        self.at = at

    def metric(self, name, value, step=None):
        super().metric(name, value, step)
        if name == "train/loss" and step == self.at:
            raise Killed()


CFG = TrainConfig(epochs=2, lr=1e-2, lr_after=1e-3, lr_drop_step=3, checkpoint_every_steps=3, keep_checkpoints=None,
                  seed=7, device="cpu")


def _loader(dataset_cls):
    return DataLoader(dataset_cls(n=8, size=(16, 16)), batch_size=2, shuffle=True)


def _model():
    torch.manual_seed(0)
    return TinyPressureNet()


def _steps(progress, name="train/loss"):
    return [(s, v) for n, v, s in progress.metrics if n == name]


def _assert_same_state(a, b):
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb), ka


def test_learning_rate_schedule():
    cfg = TrainConfig(lr=1e-3, lr_after=1e-4, lr_drop_step=100_000)
    assert learning_rate(cfg, 0) == 1e-3 and learning_rate(cfg, 99_999) == 1e-3 and learning_rate(cfg, 100_000) == 1e-4


def test_killed_training_resumes_to_the_uninterrupted_result(tmp_path, random_pressure_dataset):
    ref_progress = RecordingProgress()
    ref = _model()
    ref_result = fit(ref, _loader(random_pressure_dataset), None, pressure_vision_loss, CFG, tmp_path / "ref",
                     ref_progress)
    assert (ref_result.step, ref_result.epoch) == (8, 2)
    ref_losses = dict(_steps(ref_progress))
    assert sorted(ref_losses) == list(range(1, 9))
    lrs = dict(_steps(ref_progress, "train/lr"))
    assert lrs[3] == 1e-2 and lrs[4] == 1e-3  # 3 steps at lr, then lr_after

    # the same training, killed after step 7 (checkpoints at steps 3, 4 = epoch end, 6 = 2 batches into epoch 1)
    killed = _model()
    with pytest.raises(Killed):
        fit(killed, _loader(random_pressure_dataset), None, pressure_vision_loss, CFG, tmp_path / "run", KillAt(7))
    assert [p.name for p in list_checkpoints(tmp_path / "run")] == ["step-000000003.pt", "step-000000004.pt",
                                                                    "step-000000006.pt"]
    assert load_checkpoint(tmp_path / "run" / "step-000000006.pt").extra["step_in_epoch"] == 2

    # a new process: fresh model, resumes from step 6 (mid-epoch) and redoes step 7
    resumed_progress = RecordingProgress()
    resumed = _model()
    result = fit(resumed, _loader(random_pressure_dataset), None, pressure_vision_loss, CFG, tmp_path / "run",
                 resumed_progress)
    assert result.resumed_from.name == "step-000000006.pt"
    assert (result.step, result.epoch) == (8, 2)
    losses = _steps(resumed_progress)
    assert [s for s, _ in losses] == [7, 8]
    assert all(v == ref_losses[s] for s, v in losses)  # bit-identical losses
    _assert_same_state(resumed, ref)

    final = load_checkpoint(result.last_checkpoint)
    ref_final = load_checkpoint(ref_result.last_checkpoint)
    assert (final.step, final.epoch, final.extra["step_in_epoch"]) == (8, 2, 0)
    opt_a = torch.load(result.last_checkpoint, weights_only=True)["optimizer"]
    opt_b = torch.load(ref_result.last_checkpoint, weights_only=True)["optimizer"]
    assert opt_a["param_groups"] == opt_b["param_groups"]
    for k in opt_b["state"]:
        for field in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(opt_a["state"][k][field], opt_b["state"][k][field])
    assert ref_final.extra["train_config"]["seed"] == 7


def test_max_steps_stop_and_continue(tmp_path, random_pressure_dataset):
    ref = _model()
    fit(ref, _loader(random_pressure_dataset), None, pressure_vision_loss, CFG, tmp_path / "ref")
    part = _model()
    first = fit(part, _loader(random_pressure_dataset), None, pressure_vision_loss,
                CFG.model_copy(update={"max_steps": 5}), tmp_path / "run")
    assert (first.step, first.epoch) == (5, 1)
    assert first.last_checkpoint.name == "step-000000005.pt"  # saved although 5 % 3 != 0
    rest = _model()
    second = fit(rest, _loader(random_pressure_dataset), None, pressure_vision_loss, CFG, tmp_path / "run")
    assert second.resumed_from.name == "step-000000005.pt" and second.step == 8
    _assert_same_state(rest, ref)


def test_validation_metrics_per_epoch_and_checkpoint_pruning(tmp_path, random_pressure_dataset):
    progress = RecordingProgress()
    cfg = CFG.model_copy(update={"keep_checkpoints": 2})
    val = DataLoader(random_pressure_dataset(n=4, size=(16, 16), augment=False), batch_size=2)
    result = fit(_model(), _loader(random_pressure_dataset), val, pressure_vision_loss, cfg, tmp_path, progress,
                 predict_fn=pressure_vision_predict)
    for key in ("val/loss", "val/contact_iou", "val/volumetric_iou", "val/mae_kpa", "val/temporal_accuracy"):
        assert [s for n, _, s in progress.metrics if n == key] == [4, 8], key
    assert set(result.val_metrics) == {"loss", "contact_iou", "volumetric_iou", "mae_kpa", "temporal_accuracy"}
    assert len(list_checkpoints(tmp_path)) == 2
    assert sum(1 for _, kind in progress.artifacts if kind == "checkpoint") == 4  # steps 3, 4, 6, 8
    # a finished run resumed does nothing more
    again = fit(_model(), _loader(random_pressure_dataset), val, pressure_vision_loss, cfg, tmp_path)
    assert again.step == 8 and again.val_metrics == result.val_metrics


def test_evaluate_accumulates_and_restores_train_mode(random_pressure_dataset):
    net = _model()
    loader = DataLoader(random_pressure_dataset(n=4, size=(16, 16), augment=False), batch_size=2)
    metrics = PressureMetrics()
    out = evaluate(net, loader, metrics)
    assert net.training
    manual = PressureMetrics()
    net.eval()
    with torch.no_grad():
        for batch in loader:
            manual.update(*pressure_vision_predict(net, batch)[:2])
    assert out == pytest.approx(manual.compute(), nan_ok=True)
    both = evaluate(net, loader, {"a": PressureMetrics(), "b": PressureMetrics(0.5)},
                    lambda m, b: {"a": pressure_vision_predict(m, b), "b": pressure_vision_predict(m, b)})
    assert both["a/mae_kpa"] == pytest.approx(out["mae_kpa"])


def test_non_finite_loss_stops_with_the_step(random_pressure_dataset):
    def bad_loss(model, batch):
        return model(batch["image"]).sum() * math.inf

    with pytest.raises(FloatingPointError, match="step 1"):
        fit(_model(), _loader(random_pressure_dataset), None, bad_loss, CFG, None)


def test_pressure_former_trains_and_evaluates_on_uv_maps(tmp_path):
    torch.manual_seed(0)
    layout = synthetic_uv_layout()
    model = build_model("pressure_former", "tiny", uv_layout=layout, backbone_depth=1, decoder_depth=1, uv_size=32)
    g = torch.Generator().manual_seed(0)
    samples = [{"image": torch.rand(3, 32, 32, generator=g),
                "vertices": torch.randn(778, 3, generator=g) * 0.04 + torch.tensor([0.0, 0.0, 0.45]),
                "uv_pressure": torch.rand(32, 32, generator=g) * 20} for _ in range(4)]
    loader = DataLoader(samples, batch_size=2)
    progress = RecordingProgress()
    cfg = TrainConfig(epochs=1, checkpoint_every_steps=1, device="cpu")
    result = fit(model, loader, loader, PressureFormerLoss(), cfg, tmp_path, progress,
                 predict_fn=pressure_former_predict_uv, make_metrics=UVPressureMetrics)
    assert result.step == 2
    assert len(progress.series("train/coarse_uv_pressure_loss")) == 2
    assert {"uv_contact_iou", "uv_volumetric_iou", "loss"} <= set(result.val_metrics)
    assert 0.0 <= result.val_metrics["uv_volumetric_iou"] <= 1.0
