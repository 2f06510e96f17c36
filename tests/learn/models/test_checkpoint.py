import random

import numpy as np
import pytest
import torch
from torch import nn

from egopressure.learn.models import (
    build_model,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_pretrained_weights,
    save_checkpoint,
)
from egopressure.learn.models.checkpoint import step_checkpoint_path
from egopressure.progress import RecordingProgress


def _net():
    return nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2))


def test_save_load_round_trip_with_optimizer_and_rng(tmp_path):
    torch.manual_seed(0)
    net = _net()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.randn(3, 4)).sum().backward()
    opt.step()
    path = save_checkpoint(tmp_path / "c" / "x.pt", net, opt, step=7, epoch=2, extra={"note": "hi", "n": [1, 2]})
    assert path.is_file() and not list(path.parent.glob("*.tmp"))
    expect_torch = torch.rand(3)
    expect_np = np.random.rand(3)
    expect_py = random.random()

    torch.manual_seed(123)
    net2 = _net()
    opt2 = torch.optim.Adam(net2.parameters(), lr=1e-3)
    c = load_checkpoint(path, net2, opt2, restore_rng=True)
    assert (c.step, c.epoch, c.extra) == (7, 2, {"note": "hi", "n": [1, 2]})
    assert c.model_class.endswith("Sequential")
    for a, b in zip(net.state_dict().values(), net2.state_dict().values()):
        assert torch.equal(a, b)
    s1, s2 = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert s1.keys() == s2.keys() and all(torch.equal(s1[k]["exp_avg"], s2[k]["exp_avg"]) for k in s1)
    # RNG continues exactly where it was when saved
    assert torch.equal(torch.rand(3), expect_torch)
    assert np.array_equal(np.random.rand(3), expect_np)
    assert random.random() == expect_py


def test_latest_checkpoint_orders_by_step(tmp_path):
    net = _net()
    for s in (10, 2, 100):
        save_checkpoint(step_checkpoint_path(tmp_path, s), net, step=s)
    (tmp_path / "notes.txt").write_text("x")
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step-000000002.pt", "step-000000010.pt",
                                                            "step-000000100.pt"]
    assert latest_checkpoint(tmp_path).name == "step-000000100.pt"
    assert latest_checkpoint(tmp_path / "missing") is None


def test_failed_write_keeps_the_previous_file(tmp_path, monkeypatch):
    net = _net()
    path = save_checkpoint(tmp_path / "c.pt", net, step=1)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        save_checkpoint(path, net, step=2)
    monkeypatch.undo()
    assert load_checkpoint(path).step == 1
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"a": torch.zeros(1)}, tmp_path / "raw.pt")
    with pytest.raises(ValueError, match="raw.pt"):
        load_checkpoint(tmp_path / "raw.pt")


def test_pretrained_weights_report(tmp_path):
    src = _net()
    state = {f"model.{k}": v for k, v in src.state_dict().items()}
    state["model.extra.weight"] = torch.zeros(3)
    state["model.2.bias"] = torch.zeros(5)  # wrong shape
    torch.save({"state_dict": state, "epoch": 3}, tmp_path / "lightning.ckpt")
    dst = _net()
    report = load_pretrained_weights(dst, tmp_path / "lightning.ckpt", prefix="model.")
    assert report.loaded == ["0.bias", "0.weight", "2.weight"]
    assert report.missing == []
    assert report.unexpected == ["extra.weight"]
    assert report.shape_mismatch == [("2.bias", (5,), (2,))]
    assert torch.equal(dst[0].weight, src[0].weight)
    assert "3 tensors loaded" in report.summary()


def test_build_model_loads_user_weights_from_config_path(tmp_path):
    torch.manual_seed(0)
    a = build_model("pressure_vision_net", "mobile")
    save_checkpoint(tmp_path / "pvn.pt", a, step=5)
    progress = RecordingProgress()
    b = build_model("pressure_vision_net", "mobile", weights_path=str(tmp_path / "pvn.pt"), progress=progress)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    (report,) = b.weights_reports
    assert not report.missing and not report.unexpected and not report.shape_mismatch
    assert any("pvn.pt" in m for m in progress.messages)
    # a 3-channel checkpoint into the 4-channel model: the first conv is reported, the rest loads
    c = build_model("pressure_vision_net_keypoints", "mobile", weights_path=str(tmp_path / "pvn.pt"))
    (report4,) = c.weights_reports
    assert [k for k, _, _ in report4.shape_mismatch] == ["fpn.encoder.features.0.0.weight"]
