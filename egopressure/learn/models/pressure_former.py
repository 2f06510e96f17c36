"""PressureFormer (EgoPressure, "First Hand-projected Pressure Baseline"):
pressure as a UV map of the hand mesh, from one RGB crop and the hand vertices.

    image crop --ViT--> image feature tokens ------------------------.
    V_hand (B, 778, 3) --positional encoding + per-vertex embedding--> vertex tokens
        --transformer decoder (vertex tokens query, image tokens key/value)-->
        per-vertex features (B, 778, D) --UV scatter--> (B, D, 224, 224)
        --two conv layers--> U_pred (B, C, 224, 224) force-class logits

In the paper the ViT is HaMeR's (ViT-H/16 on a 256 x 192 crop) and V_hand are
HaMeR's vertices in the camera frame; the "paper" preset mirrors those sizes,
"small"/"tiny" are CPU presets. Weights: `backbone_weights_path` (a ViT
checkpoint, e.g. HaMeR's, keys selected by `backbone_weights_prefix`) and
`weights_path` (a whole PressureFormer checkpoint), both loaded non-strictly
with a report of missing/unexpected keys; never downloaded.

Vertex tokens: with c the mesh centroid (B, 1, 3) metres and
x = (V_hand - c) / hand_scale_m, the token is
Linear([x, sin(2^k pi x), cos(2^k pi x) for k < positional_frequencies, c])
plus a learned embedding per vertex index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal, Mapping

import torch
from torch import Tensor, nn

from egopressure.configbase import ConfigBase
from egopressure.learn.force_classes import NUM_FORCE_CLASSES, logits_to_pressure
from egopressure.learn.models.losses import (
    PRESSURE_FORMER_W1_COARSE_UV,
    PRESSURE_FORMER_W2_PRESSURE,
    coarse_uv_pressure_loss,
    pressure_former_loss,
    pressure_loss,
)
from egopressure.learn.models.pressure_vision_net import IMAGENET_MEAN, IMAGENET_STD
from egopressure.hand.uv import UVLayout, UVScatter


class PressureFormerConfig(ConfigBase):
    """PressureFormer: ViT image tokens, vertex-token transformer decoder, UV
    scatter and two conv layers."""

    backbone_name: str = "vit_huge_patch14_224"
    """timm ViT architecture (built with pretrained=False)."""

    backbone_patch_size: int | None = 16
    """Override of the ViT patch size (16: HaMeR's ViT-H/16); None = timm's."""

    backbone_depth: int | None = None
    """Override of the number of ViT blocks; None = the architecture's."""

    backbone_image_size: tuple[int, int] = (256, 192)
    """(H, W) crop the ViT is built for (HaMeR: 256 x 192); other sizes that
    are multiples of the patch size work (interpolated position embedding)."""

    backbone_weights_path: str | None = None
    """A user's ViT checkpoint (e.g. HaMeR's), loaded non-strictly."""

    backbone_weights_prefix: str = "backbone."
    """Keys of `backbone_weights_path` under this prefix go to the ViT ("" = all)."""

    decoder_dim: int = 1024
    """Width of the vertex tokens / transformer decoder."""

    decoder_depth: int = 6
    """Transformer decoder layers."""

    decoder_heads: int = 8
    """Attention heads."""

    decoder_mlp_dim: int = 1024
    """Feed-forward width of each decoder layer."""

    decoder_dropout: float = 0.0
    """Dropout in the decoder layers."""

    positional_frequencies: int = 6
    """Fourier bands of the vertex positional encoding."""

    hand_scale_m: float = 0.1
    """Vertex offsets from the centroid are divided by this (metres)."""

    num_vertices: int = 778
    """Hand-mesh vertices (MANO: 778)."""

    uv_feature_dim: int = 64
    """D, per-vertex feature width scattered into the UV map."""

    uv_size: int = 224
    """S, UV map texels per side (the release's 224 x 224)."""

    uv_v_origin: Literal["bottom", "top"] = "bottom"
    """UV v axis: "bottom" = OBJ vt (texel row 0 at v = 1)."""

    conv_hidden: int = 64
    """Channels between the two conv layers."""

    conv_kernel: int = 3
    """Kernel size of both conv layers."""

    num_classes: int = NUM_FORCE_CLASSES
    """Force classes C."""

    normalize_rgb: bool = True
    """Apply ImageNet mean/std inside forward (input RGB in [0, 1])."""

    weights_path: str | None = None
    """A user's PressureFormer checkpoint, loaded non-strictly."""


@dataclass(frozen=True)
class PressureFormerOutput:
    """Fields:
        uv_logits: (B, C, S, S) U_pred, force-class logits on the UV map.
        vertex_features: (B, V, D) per-vertex features before the scatter.
    """

    uv_logits: Tensor
    vertex_features: Tensor


def vertex_positional_encoding(vertices: Tensor, frequencies: int, hand_scale_m: float) -> Tensor:
    """(B, V, 3) camera-frame vertices, metres -> (B, V, 3 + 6 * frequencies + 3)
    (see the module docstring)."""
    centroid = vertices.mean(dim=1, keepdim=True)
    x = (vertices - centroid) / hand_scale_m
    bands = [x]
    for k in range(frequencies):
        bands += [torch.sin((2.0 ** k) * math.pi * x), torch.cos((2.0 ** k) * math.pi * x)]
    bands.append(centroid.expand_as(x))
    return torch.cat(bands, dim=-1)


class PressureFormer(nn.Module):
    """forward(image, vertices) -> PressureFormerOutput.

    Args (constructor):
        cfg: the architecture.
        uv_layout: the hand mesh's UV layout (MANO_UV_{right,left}.obj for
            real data; `synthetic_uv_layout()` in tests).

    Args (forward):
        image: (B, 3, H, W) RGB in [0, 1], the hand crop (H, W multiples of
            the patch size; `backbone_image_size` by default).
        vertices: (B, V, 3) hand vertices V_hand in the camera frame, metres.
    """

    def __init__(self, cfg: PressureFormerConfig | None = None, uv_layout: UVLayout | None = None) -> None:
        super().__init__()
        import timm

        self.cfg = cfg = cfg or PressureFormerConfig()
        if uv_layout is None:
            raise ValueError("PressureFormer: uv_layout is required (the hand mesh's UV layout)")
        if uv_layout.num_vertices != cfg.num_vertices:
            raise ValueError(f"uv_layout.num_vertices {uv_layout.num_vertices} != cfg.num_vertices {cfg.num_vertices}")
        vit_kw = dict(pretrained=False, num_classes=0, global_pool="", img_size=tuple(cfg.backbone_image_size),
                      dynamic_img_size=True)
        if cfg.backbone_patch_size is not None:
            vit_kw["patch_size"] = cfg.backbone_patch_size
        if cfg.backbone_depth is not None:
            vit_kw["depth"] = cfg.backbone_depth
        self.backbone = timm.create_model(cfg.backbone_name, **vit_kw)
        context_dim = self.backbone.embed_dim
        d = cfg.decoder_dim
        enc_dim = 3 + 6 * cfg.positional_frequencies + 3
        self.vertex_in = nn.Linear(enc_dim, d)
        self.vertex_embedding = nn.Parameter(torch.randn(cfg.num_vertices, d) * 0.02)
        self.context_in = nn.Linear(context_dim, d)
        layer = nn.TransformerDecoderLayer(d, cfg.decoder_heads, cfg.decoder_mlp_dim, cfg.decoder_dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.decoder_depth, norm=nn.LayerNorm(d))
        self.vertex_out = nn.Linear(d, cfg.uv_feature_dim)
        self.uv_scatter = UVScatter(uv_layout, cfg.uv_size, cfg.uv_v_origin)
        p = cfg.conv_kernel // 2
        self.uv_conv = nn.Sequential(
            nn.Conv2d(cfg.uv_feature_dim, cfg.conv_hidden, cfg.conv_kernel, padding=p),
            nn.ReLU(inplace=True),
            nn.Conv2d(cfg.conv_hidden, cfg.num_classes, cfg.conv_kernel, padding=p),
        )
        self.register_buffer("rgb_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def valid_texels(self) -> Tensor:
        """(S, S) bool texels covered by the UV layout."""
        return self.uv_scatter.valid_texels

    def image_tokens(self, image: Tensor) -> Tensor:
        """(B, 3, H, W) -> (B, N, context_dim) ViT patch tokens (prefix tokens dropped)."""
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"image: expected (B, 3, H, W), got {tuple(image.shape)}")
        x = (image - self.rgb_mean) / self.rgb_std if self.cfg.normalize_rgb else image
        tokens = self.backbone.forward_features(x)
        return tokens[:, getattr(self.backbone, "num_prefix_tokens", 0):]

    def forward(self, image: Tensor, vertices: Tensor) -> PressureFormerOutput:
        cfg = self.cfg
        if vertices.dim() != 3 or vertices.shape[1:] != (cfg.num_vertices, 3):
            raise ValueError(f"vertices: expected (B, {cfg.num_vertices}, 3) metres, got {tuple(vertices.shape)}")
        if vertices.shape[0] != image.shape[0]:
            raise ValueError(f"image batch {image.shape[0]} != vertices batch {vertices.shape[0]}")
        context = self.context_in(self.image_tokens(image))
        enc = vertex_positional_encoding(vertices.to(context.dtype), cfg.positional_frequencies, cfg.hand_scale_m)
        queries = self.vertex_in(enc) + self.vertex_embedding[None]
        vertex_features = self.vertex_out(self.decoder(queries, context))
        uv_logits = self.uv_conv(self.uv_scatter(vertex_features))
        return PressureFormerOutput(uv_logits=uv_logits, vertex_features=vertex_features)


RenderFn = Callable[[PressureFormerOutput, Mapping[str, Tensor]], Tensor]
"""(model output, batch) -> (B, C, H, W) P_pred: U_pred rendered onto the image
(texture-mapped class probabilities with the uncovered pixels composited as
class 0, `composite_no_pressure_background`)."""


@dataclass
class PressureFormerLoss:
    """`fit` loss of PressureFormer: L_PF = w1 * L_c + w2 * L_p.

    batch: "image" (B, 3, H, W), "vertices" (B, V, 3) metres, "uv_pressure"
    (B, S, S) kPa; for L_p also "pressure" (B, H, W) kPa image pressure and
    optionally "valid" (B, H, W) bool.

    Args:
        w1: weight of L_c (0.2 in the paper).
        w2: weight of L_p (0.05 in the paper).
        use_coarse_uv_loss: False = the paper's "PressureFormer w/o L_c".
        render_fn: renders U_pred onto the image (see `RenderFn`); None = no
            L_p (until the differentiable renderer is wired).
        render_prediction: what `render_fn` returns, "probabilities" or "logits".
    """

    w1: float = PRESSURE_FORMER_W1_COARSE_UV
    w2: float = PRESSURE_FORMER_W2_PRESSURE
    use_coarse_uv_loss: bool = True
    render_fn: RenderFn | None = None
    render_prediction: Literal["logits", "probabilities"] = "probabilities"
    class_weights: Tensor | None = None
    """(9,) cross-entropy class weights of L_c and L_p (None: plain, the paper's)."""

    def __call__(self, model: nn.Module, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        out = model(batch["image"], batch["vertices"])
        parts: dict[str, Tensor] = {}
        l_c = l_p = None
        if self.use_coarse_uv_loss:
            l_c = coarse_uv_pressure_loss(out.uv_logits, batch["uv_pressure"], _unwrap(model).valid_texels,
                                          self.class_weights)
            parts["coarse_uv_pressure_loss"] = l_c
        if self.render_fn is not None:
            p_pred = self.render_fn(out, batch)
            l_p = pressure_loss(p_pred, batch["pressure"], batch.get("valid"), prediction=self.render_prediction,
                                class_weights=self.class_weights)
            parts["pressure_loss"] = l_p
        return pressure_former_loss(l_c, l_p, self.w1, self.w2), parts


def pressure_former_predict_uv(model: nn.Module, batch: Mapping[str, Tensor]):
    """(pred_kpa, gt_kpa, valid_texels) on the UV map for `evaluate` with
    `UVPressureMetrics`: argmax class pressure of U_pred against
    batch["uv_pressure"] (B, S, S) kPa."""
    out = model(batch["image"], batch["vertices"])
    pred = logits_to_pressure(out.uv_logits, dim=1, mode="argmax")
    return pred, batch["uv_pressure"], _unwrap(model).valid_texels


def _unwrap(model: nn.Module) -> nn.Module:
    return getattr(model, "module", model)  # DataParallel / DDP
