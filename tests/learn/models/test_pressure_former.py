import torch

from egopressure.learn.models import (
    PressureFormerLoss,
    build_model,
    composite_no_pressure_background,
    model_config,
    synthetic_uv_layout,
)
from egopressure.learn.models.pressure_former import vertex_positional_encoding

TINY = dict(backbone_depth=2, decoder_depth=1, uv_size=48)


def _inputs(b=2):
    g = torch.Generator().manual_seed(0)
    image = torch.rand(b, 3, 64, 64, generator=g)
    vertices = torch.randn(b, 778, 3, generator=g) * 0.04 + torch.tensor([0.0, 0.0, 0.45])
    return image, vertices


def test_paper_preset_mirrors_hamer_sizes():
    cfg = model_config("pressure_former", "paper")
    assert cfg.backbone_patch_size == 16 and tuple(cfg.backbone_image_size) == (256, 192)
    assert cfg.uv_size == 224 and cfg.num_classes == 9 and cfg.num_vertices == 778


def test_forward_shapes_and_backward():
    torch.manual_seed(0)
    model = build_model("pressure_former", "tiny", uv_layout=synthetic_uv_layout(), **TINY)
    image, vertices = _inputs()
    out = model(image, vertices)
    assert out.uv_logits.shape == (2, 9, 48, 48)
    assert out.vertex_features.shape == (2, 778, 16)
    loss_fn = PressureFormerLoss()
    loss, parts = loss_fn(model, {"image": image, "vertices": vertices, "uv_pressure": torch.rand(2, 48, 48) * 20})
    assert set(parts) == {"coarse_uv_pressure_loss"}
    assert torch.allclose(loss, 0.2 * parts["coarse_uv_pressure_loss"])
    loss.backward()
    # gradients reach the ViT, the vertex tokens and the UV convs
    for p in (model.backbone.patch_embed.proj.weight, model.vertex_embedding, model.vertex_in.weight,
              model.uv_conv[0].weight):
        assert p.grad is not None and p.grad.abs().sum() > 0


def test_pressure_loss_through_a_render_fn():
    """L_p is computed from whatever renders U_pred onto the image; here a
    stand-in that samples the UV map at fixed uv per pixel (the lead wires the
    differentiable renderer)."""
    torch.manual_seed(0)
    model = build_model("pressure_former", "tiny", uv_layout=synthetic_uv_layout(), **TINY)
    image, vertices = _inputs(1)
    grid = torch.rand(1, 16, 16, 2) * 2 - 1
    alpha = torch.zeros(1, 16, 16)
    alpha[:, 4:12, 4:12] = 1.0

    def render_fn(out, batch):
        probs = torch.nn.functional.grid_sample(torch.softmax(out.uv_logits, 1), grid, align_corners=False)
        return composite_no_pressure_background(probs, alpha)

    loss_fn = PressureFormerLoss(render_fn=render_fn)
    batch = {"image": image, "vertices": vertices, "uv_pressure": torch.zeros(1, 48, 48),
             "pressure": torch.rand(1, 16, 16) * 10}
    loss, parts = loss_fn(model, batch)
    assert set(parts) == {"coarse_uv_pressure_loss", "pressure_loss"}
    assert torch.allclose(loss, 0.2 * parts["coarse_uv_pressure_loss"] + 0.05 * parts["pressure_loss"])
    loss.backward()
    assert model.uv_conv[2].weight.grad.abs().sum() > 0
    # w/o L_c: only the image term
    loss2, parts2 = PressureFormerLoss(render_fn=render_fn, use_coarse_uv_loss=False)(model, batch)
    assert set(parts2) == {"pressure_loss"}


def test_vertex_tokens_see_the_mesh():
    """Moving one vertex changes the output: the positional encoding reaches the decoder."""
    torch.manual_seed(0)
    model = build_model("pressure_former", "tiny", uv_layout=synthetic_uv_layout(), **TINY).eval()
    image, vertices = _inputs(1)
    moved = vertices.clone()
    moved[0, 100] += 0.01
    with torch.no_grad():
        a = model(image, vertices).vertex_features
        b = model(image, moved).vertex_features
    assert (a - b).abs().max() > 1e-6
    enc = vertex_positional_encoding(vertices, 6, 0.1)
    assert enc.shape == (1, 778, 3 + 36 + 3)
    # the centroid slot holds the mean vertex position (metres)
    assert torch.allclose(enc[0, 0, -3:], vertices[0].mean(0), atol=1e-6)
