"""Far-side rendering of the hand mesh: UV pressure -> image (L_p, PressureFormer's
image prediction) and image pressure -> UV (baking), checked against the
annotation's own image and UV pressure."""

import numpy as np
import pytest
import torch

from egopressure.learn.datasets import DatasetConfig, PressureDataset, annotated_sequences, collate
from egopressure.learn.hand_render import HandPressureRenderer, hand_uv_layout, invert_depth, \
    pressure_former_render_fn
from egopressure.learn.metrics import UVPressureMetrics

SEQ = "p_001_index_press_high_right"


@pytest.fixture(scope="module")
def batch(sim_session_dir):
    from egopressure.synth.gt_store import build_groundtruth_workspace

    ws = sim_session_dir.parent / "gt-workspace"
    build_groundtruth_workspace(sim_session_dir, ws, sequences=[SEQ])
    ds = PressureDataset(annotated_sequences(ws, [SEQ]), "static", DatasetConfig(crop_size=64))
    contact = [i for i in range(len(ds)) if float(ds[i]["pressure"].max()) > 1.0]
    return collate([ds[i] for i in contact[:12]])


@pytest.fixture(scope="module")
def renderer():
    return HandPressureRenderer(hand_uv_layout(), (64, 64))


def test_invert_depth_keeps_the_projection_and_reverses_the_order():
    v = torch.tensor([[[0.01, 0.02, 0.50], [-0.03, 0.01, 0.56], [0.0, 0.0, 0.53]]], dtype=torch.float64)
    inv, zsum = invert_depth(v)
    np.testing.assert_allclose((inv[..., :2] / inv[..., 2:]).numpy(), (v[..., :2] / v[..., 2:]).numpy(), rtol=1e-12)
    assert torch.argsort(inv[0, :, 2]).tolist() == torch.argsort(-v[0, :, 2]).tolist()
    assert float(zsum) == pytest.approx(1.06)


def test_rendered_uv_pressure_lands_on_the_image_pressure(batch, renderer):
    """The annotation's UV pressure rendered on the far side of the annotated
    mesh falls where the pad homography puts the pad's pressure."""
    img, alpha, far = renderer.render_uv_pressure(batch["uv_pressure"][:, None], batch["vertices"], batch["K"])
    rendered = img[:, 0] > 1.0
    truth = torch.nn.functional.max_pool2d((batch["pressure"] > 0).float()[:, None], 3, 1, 1)[:, 0] > 0
    assert rendered.sum() > 10
    assert (rendered & truth).sum() / rendered.sum() > 0.8  # precision against the (1-px dilated) image contact
    # far-side depth is behind the near side: larger than the nearest vertex depth
    zmin = batch["vertices"][..., 2].amin(1)
    assert bool(((far > 0) <= (alpha > 0)).all()) and bool((far.flatten(1).amax(1) > zmin).all())


def test_baked_image_pressure_matches_the_uv_pressure(batch, renderer):
    baked = renderer.bake_image_pressure(batch["pressure"], batch["vertices"], batch["K"])
    m = UVPressureMetrics(valid_texels=renderer.scatter.valid_texels)
    m.update(baked, batch["uv_pressure"])
    r = m.compute()
    assert r["uv_contact_iou"] > 0.15 and r["uv_volumetric_iou"] > 0.15
    assert float(baked[:, ~renderer.scatter.valid_texels].abs().max()) == 0.0


def test_render_fn_gives_probabilities_with_gradient_to_the_uv_logits(batch, renderer):
    logits = torch.randn(2, 9, 224, 224, requires_grad=True)

    class Out:
        uv_logits = logits

    p = pressure_former_render_fn(renderer)(Out(), {"vertices": batch["vertices"][:2], "K": batch["K"][:2]})
    assert p.shape == (2, 9, 64, 64)
    torch.testing.assert_close(p.sum(1), torch.ones(2, 64, 64))
    uncovered = p[:, 0] == 1.0
    assert uncovered.any() and (~uncovered).any()  # class 0 ("no pressure") off the mesh
    p[:, 5].sum().backward()
    assert logits.grad is not None and float(logits.grad.abs().sum()) > 0
