"""Mask refinement: the segmenter's mask sharpened by per-view colour models
(OpenCV's GrabCut), seeded by the rig's own evidence.

The built-in segmenter sees a 128-pixel crop and its boundary is soft where
skin and pad overlay look alike (light skin on the light-wood overlay: it
cuts finger edges off and spills into the hand's shadow). Within one view
and frame, though, the hand's colours and the overlay's around it are
separable: GrabCut fits one Gaussian mixture to each and relabels the
uncertain band by a graph cut. The trimap comes from what the rig knows:

- sure background: every pixel no depth measurement above the pad lands on
  (`support`, the depth support of `egopressure.init.boxes`), and the
  surround green and the dark stocking / frame (`colour_ok` false,
  `egopressure.init.boxes.keying_colour`);
- sure hand: the segmenter's mask (already cut to the support), eroded by
  `sure_erode_px`;
- the rest of the support: probably hand where the segmenter said so,
  probably background elsewhere.

Only the box around the support and the mask (plus `margin_px`) is cut.
OpenCV's GrabCut initialises its mixtures by k-means with the thread's
random generator, so the generator is seeded before each call: the result is
a pure function of the inputs. No training, no model file: nothing in the
stage key but these settings.
"""

from __future__ import annotations

import cv2
import numpy as np


def grabcut_refine(bgr: np.ndarray, mask: np.ndarray, support: np.ndarray, colour_ok: np.ndarray,
                   sure_erode_px: int = 2, iterations: int = 2, margin_px: int = 15, seed: int = 0) -> np.ndarray:
    """The refined hand mask (H, W) bool of one view.

    `bgr` (H, W, 3) uint8 colour image; `mask` (H, W) bool the segmenter's
    mask; `support` (H, W) bool pixels a depth measurement above the pad
    lands on; `colour_ok` (H, W) bool pixels that are neither surround green
    nor stocking dark (`egopressure.init.boxes.keying_colour`). The result
    lies inside `support & colour_ok`. Returns `mask` itself when there is
    nothing to cut (no sure hand or no candidate background pixel)."""
    mask = np.asarray(mask, bool)
    cand = np.asarray(support, bool) & np.asarray(colour_ok, bool)
    base = mask & cand
    k = 2 * int(sure_erode_px) + 1
    sure = cv2.erode(base.astype(np.uint8), np.ones((k, k), np.uint8)) > 0 if sure_erode_px > 0 else base
    if not sure.any() or not (cand & ~base).any():
        return mask
    ys, xs = np.nonzero(cand | mask)
    H, W = mask.shape
    y0, y1 = max(int(ys.min()) - margin_px, 0), min(int(ys.max()) + margin_px + 1, H)
    x0, x1 = max(int(xs.min()) - margin_px, 0), min(int(xs.max()) + margin_px + 1, W)
    tri = np.full((y1 - y0, x1 - x0), cv2.GC_BGD, np.uint8)
    c, b, s = cand[y0:y1, x0:x1], base[y0:y1, x0:x1], sure[y0:y1, x0:x1]
    tri[c] = cv2.GC_PR_BGD
    tri[b] = cv2.GC_PR_FGD
    tri[s] = cv2.GC_FGD
    if (tri == cv2.GC_BGD).sum() + (tri == cv2.GC_PR_BGD).sum() < 2:
        return mask
    cv2.setRNGSeed(int(seed))
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(np.ascontiguousarray(bgr[y0:y1, x0:x1]), tri, None, bgd, fgd, int(iterations), cv2.GC_INIT_WITH_MASK)
    out = np.zeros((H, W), bool)
    out[y0:y1, x0:x1] = (tri == cv2.GC_FGD) | (tri == cv2.GC_PR_FGD)
    return out


__all__ = ["grabcut_refine"]
