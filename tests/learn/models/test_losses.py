import pytest
import torch

from egopressure.learn.force_classes import pressure_to_class
from egopressure.learn.models.losses import (
    PRESSURE_FORMER_W1_COARSE_UV,
    PRESSURE_FORMER_W2_PRESSURE,
    coarse_uv_pressure_loss,
    composite_no_pressure_background,
    contact_class_weights,
    force_class_cross_entropy,
    pressure_former_loss,
    pressure_loss,
)


def test_paper_weights():
    assert PRESSURE_FORMER_W1_COARSE_UV == 0.2   # w1 with L_c
    assert PRESSURE_FORMER_W2_PRESSURE == 0.05   # w2 with L_p
    lc, lp = torch.tensor(1.0), torch.tensor(10.0)
    assert pressure_former_loss(lc, lp).item() == pytest.approx(0.2 * 1.0 + 0.05 * 10.0)
    assert pressure_former_loss(None, lp).item() == pytest.approx(0.5)
    with pytest.raises(ValueError):
        pressure_former_loss(None, None)


def test_cross_entropy_matches_torch_and_masks():
    torch.manual_seed(0)
    logits = torch.randn(2, 9, 4, 5)
    gt = torch.rand(2, 4, 5) * 70
    ref = torch.nn.functional.cross_entropy(logits, pressure_to_class(gt))
    assert force_class_cross_entropy(logits, gt).item() == pytest.approx(ref.item(), rel=1e-6)
    valid = torch.zeros(4, 5, dtype=torch.bool)
    valid[1, 2] = True
    per = torch.nn.functional.cross_entropy(logits, pressure_to_class(gt), reduction="none")
    assert force_class_cross_entropy(logits, gt, valid).item() == pytest.approx(per[:, 1, 2].mean().item(), rel=1e-6)
    assert coarse_uv_pressure_loss(logits, gt, valid).item() == pytest.approx(per[:, 1, 2].mean().item(), rel=1e-6)
    # no valid pixel: zero, still differentiable
    x = logits.clone().requires_grad_()
    z = force_class_cross_entropy(x, gt, torch.zeros(4, 5, dtype=torch.bool))
    z.backward()
    assert z.item() == 0.0 and x.grad is not None


def test_pressure_loss_from_probabilities_equals_logits_path():
    torch.manual_seed(1)
    logits = torch.randn(1, 9, 3, 3)
    gt = torch.rand(1, 3, 3) * 20
    a = pressure_loss(torch.softmax(logits, 1), gt, prediction="probabilities")
    b = pressure_loss(logits, gt, prediction="logits")
    assert a.item() == pytest.approx(b.item(), rel=1e-5)


def test_contact_class_weights_scale_the_contact_pixels_only():
    assert contact_class_weights(1.0) is None
    w = contact_class_weights(10.0)
    assert w.tolist() == [1.0] + [10.0] * 8
    with pytest.raises(ValueError, match="contact_weight"):
        contact_class_weights(0.0)
    # one pixel without pressure, one at 30 kPa: by hand, the mean of (ce_0, 10 * ce_1) over both pixels
    logits = torch.zeros(1, 9, 1, 2)
    gt = torch.tensor([[[0.0, 30.0]]])
    ce = torch.log(torch.tensor(9.0)).item()  # uniform logits
    assert force_class_cross_entropy(logits, gt).item() == pytest.approx(ce, rel=1e-6)
    assert force_class_cross_entropy(logits, gt, class_weights=w).item() == pytest.approx((ce + 10 * ce) / 2, rel=1e-6)
    probs = torch.softmax(logits, 1)
    assert pressure_loss(probs, gt, class_weights=w).item() == pytest.approx((ce + 10 * ce) / 2, rel=1e-5)
    assert pressure_loss(logits, gt, prediction="logits", class_weights=w).item() == pytest.approx(11 * ce / 2, rel=1e-5)


def test_experiment_loss_uses_the_contact_weight():
    from egopressure.learn.experiment import ExperimentConfig, make_loss_fn
    from egopressure.learn.models import build_model

    torch.manual_seed(0)
    plain = ExperimentConfig.model_validate({"model": {"name": "pressure_vision_net", "preset": "mobile"}})
    heavy = plain.model_copy(update={"loss": plain.loss.model_copy(update={"contact_class_weight": 10.0})})
    assert plain.key("d") != heavy.key("d")
    model = build_model("pressure_vision_net", "mobile").eval()
    gt = torch.zeros(2, 32, 32)
    gt[:, 10:14, 10:14] = 25.0
    batch = {"image": torch.rand(2, 3, 32, 32), "pressure": gt}
    with torch.no_grad():
        l1, _ = make_loss_fn(plain)(model, batch)
        l10, _ = make_loss_fn(heavy)(model, batch)
        logits = model(batch["image"])
    per = torch.nn.functional.cross_entropy(logits, pressure_to_class(gt), reduction="none")
    contact = gt > 0
    assert l1.item() == pytest.approx(per.mean().item(), rel=1e-5)
    assert l10.item() == pytest.approx((per + 9 * per * contact).mean().item(), rel=1e-5)


def test_composite_background_is_class_zero_outside_the_mesh():
    probs = torch.softmax(torch.randn(1, 9, 2, 2), 1)
    alpha = torch.tensor([[[1.0, 0.0], [0.5, 0.0]]])
    out = composite_no_pressure_background(probs, alpha)
    assert torch.allclose(out.sum(1), torch.ones(1, 2, 2))
    assert torch.allclose(out[0, :, 0, 0], probs[0, :, 0, 0])
    assert out[0, 0, 0, 1] == 1.0 and out[0, 1:, 0, 1].abs().sum() == 0
    # zero ground truth outside the mesh costs nothing
    loss = pressure_loss(out[..., 1:], torch.zeros(1, 2, 1))
    assert loss.item() == pytest.approx(0.0, abs=1e-6)


def test_bad_shapes_name_the_field():
    with pytest.raises(ValueError, match="logits"):
        force_class_cross_entropy(torch.randn(1, 8, 2, 2), torch.zeros(1, 2, 2))
    with pytest.raises(ValueError, match="gt pressure"):
        force_class_cross_entropy(torch.randn(1, 9, 2, 2), torch.zeros(1, 3, 2))
    with pytest.raises(ValueError, match="valid"):
        force_class_cross_entropy(torch.randn(1, 9, 2, 2), torch.zeros(1, 2, 2), torch.ones(3, 3, dtype=torch.bool))
