"""Blob detection: the active markers' light dots in an IR frame.

An active IR marker images as a small, often saturated spot a few pixels
wide. Per frame: a threshold from the image itself (robust background level
plus a multiple of its noise, and at least a fraction of the way to the
brightest pixel), connected components (OpenCV), rejection by area and shape,
and sub-pixel centroids weighted by background-subtracted intensity.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from egopressure.tracking.config import BlobDetectionConfig

_MAD_TO_SIGMA = 1.4826
"""Standard deviation of a normal distribution per unit of median absolute deviation."""


@dataclass(frozen=True)
class BlobDetection:
    """Blobs of one IR frame, brightest (largest flux) first.

    - `centroids`: (K, 2) float64, sub-pixel (u, v) in distorted pixels.
    - `area`: (K,) int, pixels above the threshold.
    - `flux`: (K,) float64, sum of background-subtracted intensity.
    - `threshold`: the intensity threshold used; `background`, `noise`: the
      frame's robust level and noise (IR intensity units).
    """

    centroids: np.ndarray
    area: np.ndarray
    flux: np.ndarray
    threshold: float
    background: float
    noise: float

    def __len__(self) -> int:
        return int(len(self.centroids))


def _empty(threshold: float, background: float, noise: float) -> BlobDetection:
    return BlobDetection(np.zeros((0, 2)), np.zeros(0, dtype=np.int64), np.zeros(0), threshold, background, noise)


def background_level(image: np.ndarray, stride: int) -> tuple[float, float]:
    """Robust background level (median) and noise (1.4826 x MAD) of an image
    (H, W), estimated on every `stride`-th pixel of every `stride`-th row."""
    sample = np.asarray(image[::stride, ::stride], dtype=np.float32).ravel()
    med = float(np.median(sample))
    mad = float(np.median(np.abs(sample - med)))
    return med, _MAD_TO_SIGMA * mad


def detect_blobs(image: np.ndarray, cfg: BlobDetectionConfig | None = None) -> BlobDetection:
    """Marker blobs in one IR frame `image` (H, W) (uint16 or float).

    Threshold = background + max(threshold_sigma x noise, peak_fraction x
    (max - background)); the 8-connected components above it (located by
    their outer contours, labelled by cv2.connectedComponentsWithStats on each
    bounding box) with an area in [min_area_px, max_area_px], a bounding-box
    aspect ratio <= max_aspect_ratio and a fill ratio >= min_fill_ratio are
    kept, at most `max_blobs`, by decreasing flux. Centroids weight each
    pixel by its intensity above the background, over the component and its
    wings (pixels within `centroid_margin_px` that exceed the background by
    `threshold_sigma` noise deviations but not the threshold).
    """
    cfg = cfg or BlobDetectionConfig()
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"detect_blobs: expected one (H, W) IR frame, got shape {img.shape}")
    bg, noise = background_level(img, cfg.background_stride)
    peak = float(img.max())
    margin = max(cfg.threshold_sigma * noise, cfg.peak_fraction * (peak - bg))
    thr = bg + margin
    if margin <= 0 or peak <= thr:
        return _empty(thr, bg, noise)
    mask = (img > thr).view(np.uint8)
    # Outer contours locate the bright regions cheaply; connected components
    # on each region's bounding box give its exact pixels.
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cents, fluxes, areas = [], [], []
    wing = cfg.threshold_sigma * noise
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if w * h < cfg.min_area_px or max(w, h) > cfg.max_aspect_ratio * min(w, h):
            continue
        roi = mask[y:y + h, x:x + w]
        _, lab, st, _ = cv2.connectedComponentsWithStats(roi, connectivity=8, ltype=cv2.CV_32S)
        px, py = c[0, 0]
        label = lab[py - y, px - x]
        area = int(st[label, cv2.CC_STAT_AREA])
        if not (cfg.min_area_px <= area <= cfg.max_area_px) or area < cfg.min_fill_ratio * w * h:
            continue
        # centroid over the component grown by a margin: its unsaturated wings
        # carry the sub-pixel information; pixels of other blobs are left out
        m = cfg.centroid_margin_px
        x0, y0 = max(x - m, 0), max(y - m, 0)
        x1, y1 = min(x + w + m, img.shape[1]), min(y + h + m, img.shape[0])
        win = img[y0:y1, x0:x1].astype(np.float32) - np.float32(bg)
        use = (win > wing) & (win <= margin)
        use[y - y0:y - y0 + h, x - x0:x - x0 + w] |= lab == label
        mom = cv2.moments(win * use)
        if mom["m00"] <= 0:
            continue
        cents.append((x0 + mom["m10"] / mom["m00"], y0 + mom["m01"] / mom["m00"]))
        fluxes.append(mom["m00"])
        areas.append(area)
    if not cents:
        return _empty(thr, bg, noise)
    fluxes = np.asarray(fluxes)
    order = np.argsort(-fluxes, kind="stable")[: cfg.max_blobs]
    return BlobDetection(np.asarray(cents, dtype=np.float64)[order], np.asarray(areas, dtype=np.int64)[order],
                         fluxes[order], thr, bg, noise)
