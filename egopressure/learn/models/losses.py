"""Force-class losses shared by the pressure models.

PressureVisionNet is trained with cross-entropy on the force classes of the
image pressure map. PressureFormer (paper, Eq. "loss_pressureformer") with

    L_PF = w1 * L_c + w2 * L_p,   w1 = 0.2, w2 = 0.05,

where L_c is the coarse UV-pressure loss (cross-entropy between the predicted
UV force-class map U_pred and the ground-truth UV pressure U_gt) and L_p the
pressure loss (cross-entropy between P_pred, U_pred rendered back onto the image
plane, and the ground-truth image pressure P_gt).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from egopressure.learn.force_classes import NUM_FORCE_CLASSES, pressure_to_class

PRESSURE_FORMER_W1_COARSE_UV = 0.2
"""w1, the weight of the coarse UV-pressure loss L_c (paper, supplementary)."""

PRESSURE_FORMER_W2_PRESSURE = 0.05
"""w2, the weight of the image pressure loss L_p (paper, supplementary)."""


def _valid_mask(valid, like: Tensor, name: str) -> Tensor | None:
    """(B, H, W) bool mask from None, (H, W) or (B, H, W)."""
    if valid is None:
        return None
    m = torch.as_tensor(valid, device=like.device).bool()
    if m.dim() == 2:
        m = m[None]
    if m.dim() != 3 or m.shape[-2:] != like.shape[-2:] or m.shape[0] not in (1, like.shape[0]):
        raise ValueError(f"{name}: expected (H, W) or (B, H, W) matching {tuple(like.shape)}, got {tuple(m.shape)}")
    return m.expand_as(like)


def _masked_mean(per_pixel: Tensor, mask: Tensor | None, anchor: Tensor) -> Tensor:
    if mask is None:
        return per_pixel.mean()
    n = mask.sum()
    if n == 0:  # nothing to supervise: a zero that keeps the graph
        return anchor.sum() * 0.0
    return per_pixel[mask].sum() / n


def _targets(logits: Tensor, gt_pressure_kpa: Tensor, name: str) -> Tensor:
    if logits.dim() != 4 or logits.shape[1] != NUM_FORCE_CLASSES:
        raise ValueError(f"{name}: expected (B, {NUM_FORCE_CLASSES}, H, W), got {tuple(logits.shape)}")
    gt = torch.as_tensor(gt_pressure_kpa, device=logits.device)
    if gt.dim() == 4 and gt.shape[1] == 1:
        gt = gt[:, 0]
    if gt.shape != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(f"gt pressure: expected (B, H, W) = {(logits.shape[0], *logits.shape[2:])}, "
                         f"got {tuple(gt.shape)}")
    return pressure_to_class(gt)


def force_class_cross_entropy(logits: Tensor, gt_pressure_kpa: Tensor, valid=None,
                              class_weights: Tensor | None = None) -> Tensor:
    """Cross-entropy between force-class logits and the classes of a
    ground-truth pressure map (PressureVisionNet's loss).

    Args:
        logits: (B, 9, H, W) force-class logits.
        gt_pressure_kpa: (B, H, W) ground-truth pressure, kPa (quantized with
            `pressure_to_class`).
        valid: optional (H, W) or (B, H, W) bool, pixels that count; the mean
            is over valid pixels.
        class_weights: optional (9,) per-class weights for `F.cross_entropy`
            (the mean then stays over valid pixels, unweighted count).

    Returns:
        scalar loss.
    """
    target = _targets(logits, gt_pressure_kpa, "logits")
    per_pixel = F.cross_entropy(logits, target, weight=class_weights, reduction="none")
    return _masked_mean(per_pixel, _valid_mask(valid, target, "valid"), logits)


def contact_class_weights(contact_weight: float, n_classes: int = 9) -> Tensor | None:
    """(n_classes,) cross-entropy class weights: 1 for "no pressure" (class 0),
    `contact_weight` for every force class above it; None when it is 1 (the
    paper's plain cross-entropy)."""
    if contact_weight <= 0:
        raise ValueError(f"contact_weight must be > 0, got {contact_weight}")
    if contact_weight == 1.0:
        return None
    w = torch.full((n_classes,), float(contact_weight))
    w[0] = 1.0
    return w


def force_class_nll_from_probabilities(probabilities: Tensor, gt_pressure_kpa: Tensor, valid=None,
                                       eps: float = 1e-6, class_weights: Tensor | None = None) -> Tensor:
    """Cross-entropy from class probabilities (e.g. a rendered softmax map):
    mean of -log(max(p[target], eps)).

    Args:
        probabilities: (B, 9, H, W), non-negative, summing to 1 over classes.
        gt_pressure_kpa: (B, H, W) kPa.
        valid: optional (H, W) or (B, H, W) bool.
    """
    target = _targets(probabilities, gt_pressure_kpa, "probabilities")
    p = probabilities.gather(1, target[:, None])[:, 0]
    per_pixel = -torch.log(p.clamp(min=eps))
    if class_weights is not None:  # as F.cross_entropy(weight=..., reduction="none")
        per_pixel = per_pixel * class_weights.to(per_pixel)[target]
    return _masked_mean(per_pixel, _valid_mask(valid, target, "valid"), probabilities)


def coarse_uv_pressure_loss(uv_logits: Tensor, uv_gt_pressure_kpa: Tensor, valid_texels=None,
                            class_weights: Tensor | None = None) -> Tensor:
    """L_c: cross-entropy between the predicted UV force-class map U_pred
    (B, 9, S, S) and the ground-truth UV pressure U_gt (B, S, S) kPa, over the
    valid texels ((S, S) or (B, S, S) bool) of the UV layout."""
    return force_class_cross_entropy(uv_logits, uv_gt_pressure_kpa, valid_texels, class_weights)


def pressure_loss(image_prediction: Tensor, gt_pressure_kpa: Tensor, valid=None,
                  prediction: Literal["logits", "probabilities"] = "probabilities",
                  class_weights: Tensor | None = None) -> Tensor:
    """L_p: cross-entropy between P_pred, the predicted force classes rendered
    back onto the image plane, and the ground-truth image pressure P_gt.

    Args:
        image_prediction: (B, 9, H, W), either rendered class probabilities
            (the default: texture-map softmax(U_pred) onto the mesh and
            composite the uncovered pixels as class 0, see
            `composite_no_pressure_background`) or rendered logits.
        gt_pressure_kpa: (B, H, W) image pressure P_gt, kPa.
        valid: optional (H, W) or (B, H, W) bool pixels that count.
        prediction: what `image_prediction` holds.
    """
    if prediction == "probabilities":
        return force_class_nll_from_probabilities(image_prediction, gt_pressure_kpa, valid, class_weights=class_weights)
    if prediction == "logits":
        return force_class_cross_entropy(image_prediction, gt_pressure_kpa, valid, class_weights)
    raise ValueError(f"pressure_loss: prediction must be 'logits' or 'probabilities', got {prediction!r}")


def composite_no_pressure_background(rendered_probabilities: Tensor, alpha: Tensor) -> Tensor:
    """Blend rendered class probabilities with "no pressure" (class 0) where the
    mesh does not cover the pixel: alpha * p + (1 - alpha) * onehot(0).

    Args:
        rendered_probabilities: (B, 9, H, W) texture-mapped softmax(U_pred).
        alpha: (B, H, W) silhouette coverage in [0, 1] (soft or hard).

    Returns:
        (B, 9, H, W) probabilities.
    """
    if alpha.shape != (rendered_probabilities.shape[0], *rendered_probabilities.shape[2:]):
        raise ValueError(f"alpha: expected (B, H, W) = "
                         f"{(rendered_probabilities.shape[0], *rendered_probabilities.shape[2:])}, "
                         f"got {tuple(alpha.shape)}")
    a = alpha[:, None]
    background = torch.zeros_like(rendered_probabilities)
    background[:, 0] = 1.0
    return a * rendered_probabilities + (1.0 - a) * background


def pressure_former_loss(l_c: Tensor | None, l_p: Tensor | None, w1: float = PRESSURE_FORMER_W1_COARSE_UV,
                         w2: float = PRESSURE_FORMER_W2_PRESSURE) -> Tensor:
    """L_PF = w1 * L_c + w2 * L_p; a term given as None is left out
    (PressureFormer w/o L_c, or L_p before a renderer is wired)."""
    terms = []
    if l_c is not None:
        terms.append(w1 * l_c)
    if l_p is not None:
        terms.append(w2 * l_p)
    if not terms:
        raise ValueError("pressure_former_loss: both L_c and L_p are None")
    return torch.stack(terms).sum()
