"""Debug renders for golden-image style tests.

Set `EGOPRESSURE_SAVE_RENDERS=<dir>` and the tests that call
`save_debug_render` write their images there as PNGs (normalised to the
image's own range unless `value_range` is given); unset, nothing is written.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import torch

SAVE_RENDERS_ENV = "EGOPRESSURE_SAVE_RENDERS"


def debug_render_dir() -> Path | None:
    """The directory of `EGOPRESSURE_SAVE_RENDERS`, or None when unset."""
    value = os.environ.get(SAVE_RENDERS_ENV, "").strip()
    return Path(value) if value else None


def to_uint8(image, value_range: tuple[float, float] | None = None) -> np.ndarray:
    """(H, W), (H, W, 1|3) or (N, H, W[, C]) (views side by side) -> uint8."""
    img = image.detach().float().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image, np.float32)
    if img.ndim == 4 or (img.ndim == 3 and img.shape[-1] not in (1, 3)):
        img = np.concatenate(list(img), axis=1)
    finite = np.isfinite(img)
    lo, hi = value_range if value_range is not None else (
        (float(img[finite].min()), float(img[finite].max())) if finite.any() else (0.0, 1.0))
    scaled = np.where(finite, (img - lo) / max(hi - lo, 1e-12), 0.0)
    out = (np.clip(scaled, 0, 1) * 255 + 0.5).astype(np.uint8)
    return out[..., ::-1] if out.ndim == 3 and out.shape[-1] == 3 else out  # RGB -> BGR for OpenCV


def save_debug_render(name: str, image, value_range: tuple[float, float] | None = None) -> Path | None:
    """Write `image` to `$EGOPRESSURE_SAVE_RENDERS/<name>.png` if the variable
    is set; returns the path written or None."""
    folder = debug_render_dir()
    if folder is None:
        return None
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / (re.sub(r"[^A-Za-z0-9_.-]+", "_", name) + ".png")
    if not cv2.imwrite(str(path), to_uint8(image, value_range)):
        raise OSError(f"could not write debug render {path}")
    return path
