"""Pressure metrics of PressureVision's evaluator, accumulated over a whole
evaluation set (EgoPressure, supplementary "Evaluation Metrics").

- Contact IoU: a pixel is in contact where pressure > `contact_threshold_kpa`
  (1.0 kPa by default). sum over all pixels of all frames of (gt & pred),
  divided by the sum of (gt | pred), divided once at the end: not a mean of
  per-frame IoUs.
- Volumetric IoU: sum of min(pred, gt) / sum of max(pred, gt) over the whole
  set; frames with no pressure in either contribute nothing (both sums get 0).
- MAE: mean absolute error in kPa over every pixel of every frame, frames
  without pressure included.
- Temporal accuracy: per frame, any_contact = (number of contact pixels > 0)
  for prediction and ground truth; the fraction of frames where they agree.

IoUs and accuracies are fractions in [0, 1] (the paper prints percent). A ratio
whose denominator is 0 over the whole set (no contact anywhere, in neither
prediction nor ground truth) is undefined and reported as NaN; MAE and
temporal accuracy are always defined once a frame was seen.

`PressureMetrics` is for image-projected pressure maps; `UVPressureMetrics`
gives the UV-map metrics of the PressureFormer evaluation (UV contact IoU, UV
volumetric IoU) restricted to valid texels. Both take numpy arrays or torch
tensors (any device); sums are kept in float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

DEFAULT_CONTACT_THRESHOLD_KPA = 1.0
"""PressureVision's contact threshold, kPa (pressure > threshold is contact)."""


def _as_tensor(x, name: str) -> Tensor:
    if isinstance(x, Tensor):
        return x.detach()
    if isinstance(x, np.ndarray) or np.isscalar(x) or isinstance(x, (list, tuple)):
        return torch.from_numpy(np.asarray(x))
    raise TypeError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")


def _frames(x, name: str) -> Tensor:
    """(B, H, W) float64 from (H, W) or (B, H, W) (or (B, 1, H, W))."""
    t = _as_tensor(x, name)
    if t.dim() == 4 and t.shape[1] == 1:
        t = t[:, 0]
    if t.dim() == 2:
        t = t[None]
    if t.dim() != 3:
        raise ValueError(f"{name}: expected (B, H, W) or (H, W) pressure maps, got shape {tuple(t.shape)}")
    t = t.to(torch.float64)
    if torch.isnan(t).any():
        raise ValueError(f"{name}: contains NaN")
    return t


@dataclass
class _Sums:
    """Running sums; `merge` adds another accumulator's (e.g. from a worker)."""

    contact_intersection: float = 0.0
    contact_union: float = 0.0
    volume_min: float = 0.0
    volume_max: float = 0.0
    abs_error_kpa: float = 0.0
    num_pixels: int = 0
    temporal_agree: int = 0
    num_frames: int = 0


@dataclass
class PressureMetrics:
    """Accumulating image-pressure metrics (contact IoU, volumetric IoU, MAE in
    kPa, temporal accuracy).

    Usage: `update(pred, gt)` per batch, `compute()` at the end.

    Args:
        contact_threshold_kpa: pressure > threshold is contact, kPa.
    """

    contact_threshold_kpa: float = DEFAULT_CONTACT_THRESHOLD_KPA
    sums: _Sums = field(default_factory=_Sums, init=False, repr=False)

    prefix: str = field(default="", kw_only=True)
    """Prepended to every key of `compute()` ("uv_" in `UVPressureMetrics`)."""

    def reset(self) -> None:
        self.sums = _Sums()

    def update(self, pred_kpa, gt_kpa, valid=None) -> None:
        """Add a batch.

        Args:
            pred_kpa: (B, H, W) or (H, W) predicted pressure, kPa (numpy/torch).
            gt_kpa: same shape, ground-truth pressure, kPa.
            valid: optional bool mask, (H, W) (shared by all frames) or
                (B, H, W): pixels outside it are ignored by every metric.
                Negative pressure (a regression output) is clipped to 0 for the
                volumetric IoU; MAE uses the values as given.
        """
        pred = _frames(pred_kpa, "pred_kpa")
        gt = _frames(gt_kpa, "gt_kpa").to(pred.device)
        if pred.shape != gt.shape:
            raise ValueError(f"pred_kpa {tuple(pred.shape)} and gt_kpa {tuple(gt.shape)} differ in shape")
        if valid is None:
            mask = torch.ones_like(gt, dtype=torch.bool)
        else:
            mask = _as_tensor(valid, "valid").to(device=gt.device).bool()
            if mask.dim() == 2:
                mask = mask[None]
            if mask.shape[-2:] != gt.shape[-2:] or mask.shape[0] not in (1, gt.shape[0]) or mask.dim() != 3:
                raise ValueError(f"valid: expected (H, W) or (B, H, W) = {tuple(gt.shape)}, got {tuple(mask.shape)}")
            mask = mask.expand_as(gt)
        thr = self.contact_threshold_kpa
        pred_contact = (pred > thr) & mask
        gt_contact = (gt > thr) & mask
        p0 = pred.clamp(min=0)
        g0 = gt.clamp(min=0)
        s = self.sums
        s.contact_intersection += float((pred_contact & gt_contact).sum())
        s.contact_union += float((pred_contact | gt_contact).sum())
        s.volume_min += float(torch.where(mask, torch.minimum(p0, g0), 0.0).sum())
        s.volume_max += float(torch.where(mask, torch.maximum(p0, g0), 0.0).sum())
        s.abs_error_kpa += float(torch.where(mask, (pred - gt).abs(), 0.0).sum())
        s.num_pixels += int(mask.sum())
        pred_any = pred_contact.flatten(1).any(dim=1)
        gt_any = gt_contact.flatten(1).any(dim=1)
        s.temporal_agree += int((pred_any == gt_any).sum())
        s.num_frames += int(gt.shape[0])

    def merge(self, other: "PressureMetrics") -> None:
        """Add another accumulator's sums (same threshold required)."""
        if other.contact_threshold_kpa != self.contact_threshold_kpa:
            raise ValueError("merge: contact thresholds differ")
        for name in vars(self.sums):
            setattr(self.sums, name, getattr(self.sums, name) + getattr(other.sums, name))

    def compute(self) -> dict[str, float]:
        """{contact_iou, volumetric_iou, mae_kpa, temporal_accuracy} (fractions;
        NaN where undefined, see the module docstring)."""
        s = self.sums
        return {
            f"{self.prefix}contact_iou": _ratio(s.contact_intersection, s.contact_union),
            f"{self.prefix}volumetric_iou": _ratio(s.volume_min, s.volume_max),
            f"{self.prefix}mae_kpa": _ratio(s.abs_error_kpa, s.num_pixels),
            f"{self.prefix}temporal_accuracy": _ratio(s.temporal_agree, s.num_frames),
        }


@dataclass
class UVPressureMetrics(PressureMetrics):
    """The UV-map pressure metrics of the PressureFormer evaluation: UV contact
    IoU and UV volumetric IoU over (B, 224, 224) UV pressure maps (kPa).

    Pass the valid-texel mask (texels covered by the UV layout) to `update`,
    or once as `valid_texels` (H, W) here. `compute()` returns
    {uv_contact_iou, uv_volumetric_iou}; `compute_all()` adds uv_mae_kpa and
    uv_temporal_accuracy.
    """

    valid_texels: object = None
    """Optional (H, W) bool mask used when `update` gets none."""

    prefix: str = field(default="uv_", kw_only=True)

    def update(self, pred_kpa, gt_kpa, valid=None) -> None:
        super().update(pred_kpa, gt_kpa, self.valid_texels if valid is None else valid)

    def compute(self) -> dict[str, float]:
        out = super().compute()
        return {f"{self.prefix}{k}": out[f"{self.prefix}{k}"] for k in ("contact_iou", "volumetric_iou")}

    def compute_all(self) -> dict[str, float]:
        return super().compute()


def _ratio(num: float, den: float) -> float:
    return float(num) / float(den) if den > 0 else math.nan


def contact_iou(pred_kpa, gt_kpa, contact_threshold_kpa: float = DEFAULT_CONTACT_THRESHOLD_KPA, valid=None) -> float:
    """Contact IoU over one set of frames (B, H, W), accumulated (not a mean
    over frames); NaN when neither has contact."""
    m = PressureMetrics(contact_threshold_kpa)
    m.update(pred_kpa, gt_kpa, valid)
    return m.compute()["contact_iou"]


def volumetric_iou(pred_kpa, gt_kpa, valid=None) -> float:
    """Volumetric IoU over one set of frames (B, H, W): sum min / sum max."""
    m = PressureMetrics()
    m.update(pred_kpa, gt_kpa, valid)
    return m.compute()["volumetric_iou"]
