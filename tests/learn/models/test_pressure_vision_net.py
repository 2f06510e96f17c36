import pytest
import torch

from egopressure.learn.models import build_model, keypoint_depth_map, pressure_vision_loss
from egopressure.learn.models.pressure_vision_net import PressureVisionNet, PressureVisionNetConfig


def test_paper_preset_config():
    from egopressure.learn.models import model_config

    cfg = model_config("pressure_vision_net", "paper")
    assert cfg.encoder_name == "se_resnext50_32x4d" and cfg.in_channels == 3 and cfg.num_classes == 9
    assert model_config("pressure_vision_net_keypoints", "paper").in_channels == 4


@pytest.mark.parametrize("name,channels", [("pressure_vision_net", 3), ("pressure_vision_net_keypoints", 4)])
def test_forward_backward_shapes(name, channels):
    torch.manual_seed(0)
    net = build_model(name, "mobile")
    image = torch.rand(2, channels, 64, 64)
    if channels == 4:
        kp = torch.rand(2, 21, 2) * 63
        image[:, 3] = keypoint_depth_map(kp, torch.full((2, 21), 450.0), (64, 64))
    logits = net(image)
    assert logits.shape == (2, 9, 64, 64)
    loss, parts = pressure_vision_loss(net, {"image": image, "pressure": torch.rand(2, 64, 64) * 30})
    loss.backward()
    first = next(net.parameters())
    assert torch.isfinite(loss) and first.grad is not None and first.grad.abs().sum() > 0


def test_any_resolution_is_padded_and_cropped():
    net = PressureVisionNet(PressureVisionNetConfig(encoder_name="mobilenet_v2")).eval()
    assert net(torch.rand(1, 3, 45, 70)).shape == (1, 9, 45, 70)


def test_bad_channels():
    net = PressureVisionNet(PressureVisionNetConfig(encoder_name="mobilenet_v2", in_channels=4))
    with pytest.raises(ValueError, match="image"):
        net(torch.rand(1, 3, 32, 32))
