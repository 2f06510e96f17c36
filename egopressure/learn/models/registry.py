"""`build_model(name, preset, **overrides)`: the pressure models by name, with
named presets.

Names:
    "pressure_vision_net"            PressureVisionNet, RGB (in_channels 3)
    "pressure_vision_net_keypoints"  PressureVisionNet + 2.5D keypoint channel (4)
    "pressure_former"                PressureFormer (needs `uv_layout=`)

Presets (see `PRESETS`):
    PressureVisionNet: "paper" (FPN + SE-ResNeXt50-32x4d, as in the paper),
        "light" (FPN + ResNet-18), "mobile" (FPN + MobileNetV2).
    PressureFormer: "paper" (HaMeR-sized ViT-H/16 on 256 x 192, 6-layer
        1024-wide decoder), "small" (ViT-S/16), "tiny" (ViT-Ti/16).
"""

from __future__ import annotations

from typing import Any

from torch import nn

from egopressure.configbase import ConfigBase
from egopressure.learn.models.checkpoint import WeightsReport, load_pretrained_weights
from egopressure.learn.models.pressure_former import PressureFormer, PressureFormerConfig
from egopressure.learn.models.pressure_vision_net import PressureVisionNet, PressureVisionNetConfig
from egopressure.hand.uv import UVLayout
from egopressure.progress import NULL_PROGRESS, Progress

_PVN_PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(encoder_name="se_resnext50_32x4d"),
    "light": dict(encoder_name="resnet18"),
    "mobile": dict(encoder_name="mobilenet_v2"),
}

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "pressure_vision_net": {k: dict(v, in_channels=3) for k, v in _PVN_PRESETS.items()},
    "pressure_vision_net_keypoints": {k: dict(v, in_channels=4) for k, v in _PVN_PRESETS.items()},
    "pressure_former": {
        "paper": dict(backbone_name="vit_huge_patch14_224", backbone_patch_size=16, backbone_image_size=(256, 192),
                      decoder_dim=1024, decoder_depth=6, decoder_heads=8, decoder_mlp_dim=1024,
                      uv_feature_dim=64, conv_hidden=64),
        "small": dict(backbone_name="vit_small_patch16_224", backbone_patch_size=None,
                      backbone_image_size=(256, 192), decoder_dim=256, decoder_depth=3, decoder_heads=8,
                      decoder_mlp_dim=512, uv_feature_dim=32, conv_hidden=32),
        "tiny": dict(backbone_name="vit_tiny_patch16_224", backbone_patch_size=None,
                     backbone_image_size=(256, 192), decoder_dim=128, decoder_depth=2, decoder_heads=4,
                     decoder_mlp_dim=256, uv_feature_dim=16, conv_hidden=16),
    },
}
"""Per model name, per preset, the config fields that differ from the defaults."""

_CONFIGS: dict[str, type[ConfigBase]] = {
    "pressure_vision_net": PressureVisionNetConfig,
    "pressure_vision_net_keypoints": PressureVisionNetConfig,
    "pressure_former": PressureFormerConfig,
}


def list_models() -> dict[str, list[str]]:
    """{model name: [preset names]}."""
    return {name: list(p) for name, p in PRESETS.items()}


def model_config(name: str, preset: str = "paper", **overrides: Any) -> ConfigBase:
    """The typed config of a model preset, with field overrides."""
    if name not in PRESETS:
        raise KeyError(f"model name {name!r}: expected one of {sorted(PRESETS)}")
    if preset not in PRESETS[name]:
        raise KeyError(f"preset {preset!r} of {name!r}: expected one of {sorted(PRESETS[name])}")
    return _CONFIGS[name](**{**PRESETS[name][preset], **overrides})


def build_model_from_config(cfg: ConfigBase, *, uv_layout: UVLayout | None = None,
                            progress: Progress = NULL_PROGRESS) -> nn.Module:
    """Build the model of a config and load its user weights (if any).

    PressureFormer: `backbone_weights_path` (with `backbone_weights_prefix`)
    into the ViT, then `weights_path` into the whole model. Each load is
    non-strict; its `WeightsReport` is reported through `progress.message` and
    kept in `model.weights_reports`.
    """
    reports: list[WeightsReport] = []
    if isinstance(cfg, PressureVisionNetConfig):
        model: nn.Module = PressureVisionNet(cfg)
    elif isinstance(cfg, PressureFormerConfig):
        model = PressureFormer(cfg, uv_layout)
        if cfg.backbone_weights_path:
            reports.append(load_pretrained_weights(model.backbone, cfg.backbone_weights_path,
                                                   prefix=cfg.backbone_weights_prefix))
    else:
        raise TypeError(f"build_model_from_config: unknown config type {type(cfg).__name__}")
    if cfg.weights_path:
        reports.append(load_pretrained_weights(model, cfg.weights_path))
    for r in reports:
        progress.message(r.summary())
    model.weights_reports = reports
    return model


def build_model(name: str, preset: str = "paper", *, uv_layout: UVLayout | None = None,
                progress: Progress = NULL_PROGRESS, **overrides: Any) -> nn.Module:
    """Build a pressure model by name and preset (weights never downloaded).

    Args:
        name: "pressure_vision_net", "pressure_vision_net_keypoints" or
            "pressure_former".
        preset: a preset of `PRESETS[name]`.
        uv_layout: PressureFormer's UV layout (required for it).
        progress: receives the weight-loading reports.
        **overrides: config fields (e.g. `weights_path=...`, `backbone_depth=2`).
    """
    return build_model_from_config(model_config(name, preset, **overrides), uv_layout=uv_layout,
                                   progress=progress)
