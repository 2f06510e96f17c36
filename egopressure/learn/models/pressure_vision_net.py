"""PressureVisionNet (Grady et al. 2022) and EgoPressure's extension with the
2.5D keypoint channel: an encoder-decoder segmentation network (FPN decoder)
that predicts a force-class map in the image.

The paper's configuration is `segmentation_models_pytorch.FPN(encoder_name=
"se_resnext50_32x4d", classes=9, in_channels=3)` (ImageNet-pretrained encoder;
here always built with `encoder_weights=None`, weights come from a user's
checkpoint via `weights_path`), in_channels=4 for RGB + 2.5D keypoints.
"""

from __future__ import annotations

from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from egopressure.configbase import ConfigBase
from egopressure.learn.force_classes import NUM_FORCE_CLASSES, logits_to_pressure
from egopressure.learn.models.losses import force_class_cross_entropy

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class PressureVisionNetConfig(ConfigBase):
    """PressureVisionNet (FPN segmentation network over force classes)."""

    encoder_name: str = "se_resnext50_32x4d"
    """segmentation_models_pytorch encoder ("se_resnext50_32x4d" in the paper)."""

    in_channels: int = 3
    """3 = RGB (PressureVisionNet); 4 = RGB + the 2.5D keypoint channel."""

    num_classes: int = NUM_FORCE_CLASSES
    """Force classes C."""

    decoder_pyramid_channels: int = 256
    """FPN pyramid width (smp default)."""

    decoder_segmentation_channels: int = 128
    """FPN segmentation-branch width (smp default)."""

    decoder_dropout: float = 0.2
    """Dropout before the segmentation head (smp default)."""

    normalize_rgb: bool = True
    """Apply ImageNet mean/std to channels 0-2 inside forward (input RGB in
    [0, 1]); the keypoint channel is passed as rendered."""

    weights_path: str | None = None
    """A user's checkpoint to initialise from (loaded non-strictly, with a
    report of missing/unexpected keys); None = random init."""


class PressureVisionNet(nn.Module):
    """Image -> force-class logits.

    forward(image): image (B, in_channels, H, W): RGB in [0, 1] (channels
    0-2), plus the 2.5D keypoint map (`keypoint_depth_map`) as channel 3 when
    in_channels = 4. Any H, W: the input is zero-padded (after normalisation)
    to a multiple of 32 and the output cropped back.
    Returns (B, C, H, W) force-class logits.
    """

    def __init__(self, cfg: PressureVisionNetConfig | None = None) -> None:
        super().__init__()
        import segmentation_models_pytorch as smp

        self.cfg = cfg = cfg or PressureVisionNetConfig()
        if cfg.in_channels < 3:
            raise ValueError(f"PressureVisionNetConfig.in_channels: expected >= 3, got {cfg.in_channels}")
        self.fpn = smp.FPN(
            encoder_name=cfg.encoder_name,
            encoder_weights=None,
            in_channels=cfg.in_channels,
            classes=cfg.num_classes,
            decoder_pyramid_channels=cfg.decoder_pyramid_channels,
            decoder_segmentation_channels=cfg.decoder_segmentation_channels,
            decoder_dropout=cfg.decoder_dropout,
        )
        self.register_buffer("rgb_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: Tensor) -> Tensor:
        if image.dim() != 4 or image.shape[1] != self.cfg.in_channels:
            raise ValueError(f"image: expected (B, {self.cfg.in_channels}, H, W), got {tuple(image.shape)}")
        x = image
        if self.cfg.normalize_rgb:
            x = torch.cat([(x[:, :3] - self.rgb_mean) / self.rgb_std, x[:, 3:]], dim=1)
        h, w = x.shape[-2:]
        ph, pw = (-h) % 32, (-w) % 32
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph))
        return self.fpn(x)[..., :h, :w]


def pressure_vision_loss(model: nn.Module, batch: Mapping[str, Tensor],
                         class_weights: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    """Training loss of PressureVisionNet for `fit`: cross-entropy on the force
    classes (optionally class-weighted, see `contact_class_weights`).

    batch: "image" (B, 3|4, H, W), "pressure" (B, H, W) kPa, optional "valid"
    (B, H, W) bool.
    """
    logits = model(batch["image"])
    loss = force_class_cross_entropy(logits, batch["pressure"], batch.get("valid"), class_weights)
    return loss, {"force_class_ce": loss}


def pressure_vision_predict(model: nn.Module, batch: Mapping[str, Tensor]):
    """(pred_kpa, gt_kpa, valid) for `evaluate`: the argmax class pressure of
    the logits against batch["pressure"] (B, H, W) kPa."""
    pred = logits_to_pressure(model(batch["image"]), dim=1, mode="argmax")
    return pred, batch["pressure"], batch.get("valid")
