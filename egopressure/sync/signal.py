"""The marker-light signal: per IR frame, how strongly the active markers shine,
and where in a camera's stream they switch on and off.

- Static cameras know where each marker projects (calibration: the depth
  sensor's pose `world_to_depth()` and intrinsics). A marker's local contrast
  is the peak in a small window at its projection minus the median of a ring
  around it; the frame's signal is the `min_lit_markers`-th largest contrast,
  which stays high when the hand hides some markers.
- The head-mounted camera moves, so it uses a generic spot measure: the mean
  of the brightest pixels of a white top-hat (the image minus its
  morphological opening), which keeps spots no larger than the markers' and
  drops smooth scene content.

The lit / dark threshold comes from the data: a two-level Otsu split of the
signal over all frames of the camera, accepted only if the two classes are
well separated (`min_separation`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from egopressure.rig.camera import CameraCalibration, matrix_to_rt, project_points
from egopressure.rig.markers import MarkerLayout
from egopressure.sync.config import SyncConfig

CHUNK_FRAMES = 64
"""Frames read at a time from a lazy IR source (bounds memory, not results)."""


class SyncError(ValueError):
    """Sync cannot align the streams; the message names the camera or stream."""


class FrameSource(Protocol):
    """IR frames: an (N, H, W) array, an h5py dataset, or any object with
    len() and integer (optionally slice) indexing to (H, W) uint16 frames."""

    def __len__(self) -> int: ...

    def __getitem__(self, index): ...


def read_frames(ir: FrameSource, start: int, stop: int) -> np.ndarray:
    """Frames [start, stop) of a source as an (n, H, W) array."""
    try:
        block = np.asarray(ir[start:stop])
        if block.ndim == 3:
            return block
    except (TypeError, ValueError, IndexError, KeyError):
        pass
    return np.stack([np.asarray(ir[i]) for i in range(start, stop)])


def marker_projections(calibration: CameraCalibration, layout: MarkerLayout, margin_px: int = 0) -> np.ndarray:
    """Pixels (K, 2) in the IR (depth sensor) image of the markers of a static
    camera that lie in front of it and at least `margin_px` inside the image."""
    R, T = matrix_to_rt(calibration.world_to_depth())
    intr = calibration.depth
    in_front = (layout.positions @ R.T + T)[:, 2] > 0
    uv = project_points(layout.positions, R, T, intr)
    inside = ((uv[:, 0] >= margin_px) & (uv[:, 0] <= intr.width - 1 - margin_px)
              & (uv[:, 1] >= margin_px) & (uv[:, 1] <= intr.height - 1 - margin_px))
    return uv[in_front & inside]


def static_marker_signal(ir: FrameSource, uv: np.ndarray, cfg: SyncConfig | None = None) -> np.ndarray:
    """Frame signal (F,) float64 of a static camera whose markers project to
    `uv` (K, 2) pixels: per marker, the window peak minus the ring median
    (local contrast), then the `min_lit_markers`-th largest over markers."""
    cfg = cfg or SyncConfig()
    F = len(ir)
    if len(uv) == 0 or F == 0:
        return np.zeros(F)
    w, r = cfg.marker_window_px, cfg.marker_ring_px
    first = np.asarray(ir[0])
    H, W = first.shape
    half = w + r
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1]
    inner = (np.abs(yy) <= w) & (np.abs(xx) <= w)
    centres = np.rint(uv).astype(int)
    boxes = []
    for u, v in centres:
        x0, x1 = max(u - half, 0), min(u + half + 1, W)
        y0, y1 = max(v - half, 0), min(v + half + 1, H)
        sub_inner = inner[y0 - (v - half):y1 - (v - half), x0 - (u - half):x1 - (u - half)]
        boxes.append((y0, y1, x0, x1, sub_inner))
    k = min(cfg.min_lit_markers, len(uv))
    out = np.zeros(F)
    for start in range(0, F, CHUNK_FRAMES):
        block = read_frames(ir, start, min(start + CHUNK_FRAMES, F)).astype(np.float32)
        contrast = np.empty((len(block), len(boxes)), dtype=np.float32)
        for m, (y0, y1, x0, x1, sub_inner) in enumerate(boxes):
            patch = block[:, y0:y1, x0:x1]
            peak = patch[:, sub_inner].max(axis=1)
            ring = patch[:, ~sub_inner]
            bg = np.median(ring, axis=1) if ring.shape[1] else np.zeros(len(block), np.float32)
            contrast[:, m] = peak - bg
        out[start:start + len(block)] = np.partition(contrast, len(boxes) - k, axis=1)[:, len(boxes) - k]
    return out


def spot_signal(ir: FrameSource, cfg: SyncConfig | None = None) -> np.ndarray:
    """Frame signal (F,) of a camera without known marker positions: the mean
    of the `min_lit_markers` x `spot_pixels` largest values of the white
    top-hat (radius `spot_radius_px` + 1) of each frame."""
    cfg = cfg or SyncConfig()
    F = len(ir)
    r = cfg.spot_radius_px + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    K = cfg.min_lit_markers * cfg.spot_pixels
    out = np.zeros(F)
    for start in range(0, F, CHUNK_FRAMES):
        block = read_frames(ir, start, min(start + CHUNK_FRAMES, F))
        for i, frame in enumerate(block):
            img = np.ascontiguousarray(frame)
            if img.dtype not in (np.uint8, np.uint16, np.float32):
                img = img.astype(np.float32)
            th = cv2.morphologyEx(img, cv2.MORPH_TOPHAT, kernel).ravel()
            kk = min(K, th.size)
            out[start + i] = float(np.partition(th, th.size - kk)[th.size - kk:].astype(np.float64).mean())
    return out


def camera_light_signal(ir: FrameSource, calibration: CameraCalibration, layout: MarkerLayout,
                        cfg: SyncConfig | None = None) -> np.ndarray:
    """The marker-light signal (F,) of one camera: marker-local contrast for a
    static camera that sees markers, the spot measure otherwise."""
    cfg = cfg or SyncConfig()
    if calibration.is_static:
        uv = marker_projections(calibration, layout, cfg.edge_margin_px)
        if len(uv):
            return static_marker_signal(ir, uv, cfg)
    return spot_signal(ir, cfg)


# -- lit / dark ---------------------------------------------------------------------------


def otsu_split(values: np.ndarray) -> tuple[float, float]:
    """Two-level Otsu split of 1-D values: (threshold, separation), where
    separation = (mean_high - mean_low) / (std_low + std_high) (inf for two
    noise-free levels, 0 for a constant signal)."""
    v = np.sort(np.asarray(values, dtype=np.float64))
    n = len(v)
    if n < 2 or v[0] == v[-1]:
        return float(v[-1]) if n else 0.0, 0.0
    c1 = np.cumsum(v)
    c2 = np.cumsum(v * v)
    i = np.arange(1, n)  # low class = v[:i]
    w0, w1 = i / n, (n - i) / n
    m0 = c1[i - 1] / i
    m1 = (c1[-1] - c1[i - 1]) / (n - i)
    between = w0 * w1 * (m1 - m0) ** 2
    between[v[i] == v[i - 1]] = -1  # split only between distinct values
    k = int(np.argmax(between)) + 1
    mu0, mu1 = m0[k - 1], m1[k - 1]
    s0 = np.sqrt(max(c2[k - 1] / k - mu0 * mu0, 0.0))
    s1 = np.sqrt(max((c2[-1] - c2[k - 1]) / (n - k) - mu1 * mu1, 0.0))
    spread = s0 + s1
    sep = float("inf") if spread == 0 else float((mu1 - mu0) / spread)
    return float(0.5 * (v[k - 1] + v[k])), sep


@dataclass(frozen=True)
class MarkerSwitching:
    """Where the markers are lit in one camera's stream (frame = file index).

    - `lit` (F,) bool per frame; `threshold`, `separation` of the Otsu split.
    - `first_lit`: first lit frame; `last_lit`: last lit frame.
    - `first_dark`: the first frame after `last_lit` (-1 if the stream ends lit).
    - `occluded`: dark frames between `first_lit` and `last_lit` (markers
      hidden or out of view while on).
    """

    lit: np.ndarray
    threshold: float
    separation: float
    first_lit: int
    last_lit: int
    first_dark: int
    occluded: int


def detect_switching(signal: np.ndarray, token: str, cfg: SyncConfig | None = None) -> MarkerSwitching:
    """Lit frames of one camera from its light signal (F,); raises `SyncError`
    (naming the camera) when no frame is convincingly lit."""
    cfg = cfg or SyncConfig()
    s = np.asarray(signal, dtype=np.float64)
    if len(s) == 0:
        raise SyncError(f"camera {token!r}: the IR stream has no frames")
    thr, sep = otsu_split(s)
    if sep < cfg.min_separation:
        raise SyncError(f"camera {token!r}: markers lit in no frame (its IR light signal has no "
                        f"two well-separated levels: separation {sep:.2f} < min_separation {cfg.min_separation})")
    lit = s > thr
    idx = np.nonzero(lit)[0]
    first, last = int(idx[0]), int(idx[-1])
    first_dark = last + 1 if last + 1 < len(s) else -1
    occluded = int((last - first + 1) - len(idx))
    return MarkerSwitching(lit, thr, sep, first, last, first_dark, occluded)
