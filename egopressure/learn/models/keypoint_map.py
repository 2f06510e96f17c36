"""The 2.5D keypoint channel of the EgoPressure image-projected baseline
(PressureVisionNet + hand pose): the 21 hand joints projected into the image,
carrying their camera-frame depth in millimetres, rendered as one extra input
channel (paper, "Baseline model with Additional 2.5D Keypoints").

How the channel is rendered (exactly):

- Pixel centres are at integer coordinates (x = column, y = row), the OpenCV
  convention of the keypoints' pixel coordinates.
- Every joint with a finite, positive depth is drawn (`mode="disc"`) as a disc
  of radius `radius_px` around its projection, or (`mode="skeleton"`) every bone
  of the 21-keypoint hand skeleton (`HAND_BONES`) is drawn as a capsule of
  half-width `radius_px` whose depth is interpolated linearly (in the image)
  between its two joints. Joints with depth <= 0 or NaN are skipped (with their
  bones).
- A pixel covered by several joints/bones keeps the smallest depth (the nearest
  joint, a z-buffer), so an occluding finger stays visible.
- The pixel value is depth_mm / `depth_scale_mm` (1000 by default: the depth in
  metres, 0.2-1.0 for a hand in front of the camera, a range comparable to the
  normalised RGB channels); pixels without a joint are 0.

Keypoint order: 0 wrist; 1-4 thumb; 5-8 index; 9-12 middle; 13-16 ring;
17-20 pinky (each base -> tip), as in FORMATS.md.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import Tensor

from egopressure.configbase import ConfigBase

NUM_HAND_KEYPOINTS = 21

HAND_BONES: tuple[tuple[int, int], ...] = tuple(
    (0 if k == 0 else base + k - 1, base + k) for base in (1, 5, 9, 13, 17) for k in range(4)
)
"""The 20 bones (parent, child) of the 21-keypoint skeleton."""


class KeypointDepthMapConfig(ConfigBase):
    """How the 2.5D keypoint channel is rendered."""

    mode: Literal["disc", "skeleton"] = "disc"
    """"disc": one disc per joint; "skeleton": capsules along the 20 bones."""

    radius_px: float = 4.0
    """Disc radius / capsule half-width, pixels of the network input."""

    depth_scale_mm: float = 1000.0
    """Pixel value = depth_mm / depth_scale_mm (1000: depth in metres)."""


def keypoint_depth_map(keypoints_px, depth_mm, image_size: tuple[int, int],
                       cfg: KeypointDepthMapConfig | None = None):
    """Render the 2.5D keypoint channel.

    Args:
        keypoints_px: (21, 2) or (B, 21, 2) joint projections (x, y), pixels of
            the network input image (OpenCV convention, centres at integers).
        depth_mm: (21,) or (B, 21) camera-frame depth (z) of each joint, mm.
        image_size: (H, W) of the map, pixels.
        cfg: rendering settings (`KeypointDepthMapConfig()` by default).

    Returns:
        (H, W) or (B, H, W) float32 map (numpy in -> numpy out), values
        depth_mm / depth_scale_mm where a joint/bone covers the pixel, else 0.
    """
    cfg = cfg or KeypointDepthMapConfig()
    is_numpy = not isinstance(keypoints_px, Tensor)
    kp = torch.as_tensor(np.asarray(keypoints_px) if is_numpy else keypoints_px).to(torch.float32)
    dep = torch.as_tensor(np.asarray(depth_mm) if not isinstance(depth_mm, Tensor) else depth_mm,
                          device=kp.device).to(torch.float32)
    single = kp.dim() == 2
    if single:
        kp, dep = kp[None], dep[None] if dep.dim() == 1 else dep
    if kp.dim() != 3 or kp.shape[1:] != (NUM_HAND_KEYPOINTS, 2):
        raise ValueError(f"keypoints_px: expected (21, 2) or (B, 21, 2), got {tuple(kp.shape)}")
    if dep.shape != kp.shape[:2]:
        raise ValueError(f"depth_mm: expected {tuple(kp.shape[:2])}, got {tuple(dep.shape)}")
    if len(image_size) != 2 or min(image_size) <= 0:
        raise ValueError(f"image_size: expected (H, W) > 0, got {image_size}")
    if cfg.radius_px <= 0 or cfg.depth_scale_mm <= 0:
        raise ValueError("KeypointDepthMapConfig: radius_px and depth_scale_mm must be > 0")
    h, w = int(image_size[0]), int(image_size[1])

    ok = torch.isfinite(dep) & (dep > 0) & torch.isfinite(kp).all(-1)  # (B, 21)
    dep = torch.where(ok, dep, torch.zeros_like(dep))
    kp = torch.where(ok[..., None], kp, torch.zeros_like(kp))
    ys = torch.arange(h, dtype=torch.float32, device=kp.device).view(1, 1, h, 1)
    xs = torch.arange(w, dtype=torch.float32, device=kp.device).view(1, 1, 1, w)
    r2 = float(cfg.radius_px) ** 2

    if cfg.mode == "disc":
        d2 = (xs - kp[..., 0, None, None]) ** 2 + (ys - kp[..., 1, None, None]) ** 2  # (B, 21, H, W)
        covered = (d2 <= r2) & ok[..., None, None]
        depth = dep[..., None, None].expand_as(d2)
    elif cfg.mode == "skeleton":
        bones = torch.tensor(HAND_BONES, device=kp.device)
        a, b = kp[:, bones[:, 0]], kp[:, bones[:, 1]]          # (B, 20, 2)
        za, zb = dep[:, bones[:, 0]], dep[:, bones[:, 1]]      # (B, 20)
        bone_ok = ok[:, bones[:, 0]] & ok[:, bones[:, 1]]
        ab = b - a
        len2 = (ab ** 2).sum(-1).clamp(min=1e-12)
        t = ((xs - a[..., 0, None, None]) * ab[..., 0, None, None]
             + (ys - a[..., 1, None, None]) * ab[..., 1, None, None]) / len2[..., None, None]
        t = t.clamp(0.0, 1.0)                                   # (B, 20, H, W)
        cx = a[..., 0, None, None] + t * ab[..., 0, None, None]
        cy = a[..., 1, None, None] + t * ab[..., 1, None, None]
        d2 = (xs - cx) ** 2 + (ys - cy) ** 2
        covered = (d2 <= r2) & bone_ok[..., None, None]
        depth = za[..., None, None] + t * (zb - za)[..., None, None]
        # a lone valid joint (its bones dropped) still gets its disc
        lone = ok.clone()
        lone[:, bones[:, 0]] &= ~bone_ok
        lone[:, bones[:, 1]] &= ~bone_ok
        d2j = (xs - kp[..., 0, None, None]) ** 2 + (ys - kp[..., 1, None, None]) ** 2
        covered = torch.cat([covered, (d2j <= r2) & lone[..., None, None]], dim=1)
        depth = torch.cat([depth, dep[..., None, None].expand_as(d2j)], dim=1)
    else:
        raise ValueError(f"KeypointDepthMapConfig.mode: expected 'disc' or 'skeleton', got {cfg.mode!r}")

    nearest = torch.where(covered, depth, torch.full_like(depth, float("inf"))).amin(dim=1)  # (B, H, W)
    out = torch.where(torch.isfinite(nearest), nearest / float(cfg.depth_scale_mm), torch.zeros_like(nearest))
    if single:
        out = out[0]
    return out.cpu().numpy() if is_numpy else out
