"""Hand boxes: from the rig itself (colour and depth keying) or from a detector.

Rig keying (`rig_hand_box`), no detector needed: a colour pixel belongs to
the hand when

- a depth measurement above the pad lands on it: depth pixels are
  back-projected to the world (the device's calibration), those at z <
  -`min_height_m` (the pad is z = 0, the hand at z < 0) inside the workspace
  box around the pad are projected into the colour image; and
- it is not the chroma-key green of the surround (G dominates R and B); and
- it is not the black forearm stocking (its red channel is dark: skin of
  every tone reflects red, the stocking does not).

The depth support is grown by a few pixels (the depth sensor is coarser and
holed), the largest connected component is the hand, and its bounding box is
returned. Returns None when no component reaches `min_area_px` (a view that
does not see the hand).

Detector (`DetectorBoxes`): an ONNX model with input (1, 3, S, S) float32 RGB
in [0, 1] (the image letterboxed into the square, top-left aligned) and
outputs `boxes` (1, N, 4) x0, y0, x1, y1 in the input's pixels and `scores`
(1, N); the best box above `min_score` is mapped back to image pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from egopressure.rig.camera import CameraCalibration


@dataclass(frozen=True)
class KeyingParams:
    """Thresholds of the rig keying (see the module docstring)."""

    min_height_m: float = 0.004
    """Hand pixels lie at least this far above the pad plane, metres."""
    workspace_m: tuple[float, float, float] = (0.30, 0.30, 0.40)
    """Half extents |x|, |y| and the height above the pad of the workspace, metres."""
    green_margin: float = 18.0
    """A pixel is surround green when G exceeds max(R, B) by this much (0..255)."""
    dark_red: float = 55.0
    """Pixels whose red channel is below this (0..255) are the stocking / frame."""
    grow_px: int = 3
    """Dilation of the depth support, pixels."""
    min_area_px: int = 60
    """Smallest hand component, pixels."""


_RAYS: dict = {}


def color_rays(calib: CameraCalibration) -> np.ndarray:
    """(H, W, 3) camera-frame rays (x/z, y/z, 1) of every colour pixel, distortion removed (cached)."""
    c = calib.color
    key = (calib.token, c)
    if key not in _RAYS:
        v, u = np.mgrid[0:c.height, 0:c.width].astype(np.float64)
        uv = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
        xy = cv2.undistortPoints(uv, c.K, c.dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9))
        xy = xy.reshape(c.height, c.width, 2)
        _RAYS[key] = np.concatenate([xy, np.ones((c.height, c.width, 1))], -1).astype(np.float32)
    return _RAYS[key]


def depth_support(depth_mm: np.ndarray, calib: CameraCalibration, params: KeyingParams = KeyingParams()
                  ) -> np.ndarray:
    """(H, W) bool colour pixels hit by a depth measurement above the pad.

    `depth_mm` (Hd, Wd) uint16 in the depth sensor's frame (as recorded): only
    the points above the pad and inside the workspace are moved to the colour
    camera and projected (with distortion), so this costs a fraction of a
    full depth -> colour registration."""
    from egopressure.rig.registration import depth_pixel_rays

    c, d = calib.color, calib.depth
    if depth_mm.shape != (d.height, d.width):
        raise ValueError(f"depth image is {depth_mm.shape}, depth intrinsics say {(d.height, d.width)}")
    key = ("depth", calib.token, d)
    if key not in _RAYS:
        _RAYS[key] = depth_pixel_rays(d).astype(np.float32)
    rays = _RAYS[key]
    valid = depth_mm > 0
    z = depth_mm[valid].astype(np.float32) / 1000.0
    p_d = rays[valid] * z[:, None]
    w2d = calib.world_to_depth()
    d2w = np.linalg.inv(w2d).astype(np.float32)
    pw = p_d @ d2w[:3, :3].T + d2w[:3, 3]
    hx, hy, hz = params.workspace_m
    keep = (pw[:, 2] < -params.min_height_m) & (pw[:, 2] > -hz) & (np.abs(pw[:, 0]) < hx) & (np.abs(pw[:, 1]) < hy)
    out = np.zeros((c.height, c.width), np.uint8)
    if keep.any():
        pc = p_d[keep] @ calib.depth_to_color[:3, :3].T.astype(np.float32) + calib.depth_to_color[:3, 3]
        pc = pc[pc[:, 2] > 1e-3].astype(np.float64)
        if len(pc):
            uv, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), c.K, c.dist)
            uv = np.floor(uv.reshape(-1, 2) + 0.5).astype(np.int64)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
            out[uv[ok, 1], uv[ok, 0]] = 1
    # The depth sensor is coarser than the colour camera: close the gaps between splats.
    k = 2 * params.grow_px + 1
    return cv2.dilate(out, np.ones((k, k), np.uint8)) > 0


def keying_mask(bgr: np.ndarray, depth_mm: np.ndarray, calib: CameraCalibration,
                params: KeyingParams = KeyingParams()) -> np.ndarray:
    """(H, W) bool candidate hand pixels of one static colour view (module docstring).

    `bgr` (H, W, 3) uint8, `depth_mm` (Hd, Wd) uint16 in the depth sensor's
    frame (`SequenceFrames.depth`)."""
    return depth_support(depth_mm, calib, params) & keying_colour(bgr, params)


def keying_colour(bgr: np.ndarray, params: KeyingParams = KeyingParams()) -> np.ndarray:
    """(H, W) bool pixels of `bgr` (H, W, 3) uint8 that are neither surround
    green (G exceeds max(R, B) by `green_margin`) nor stocking dark (R below
    `dark_red`): the keying's colour rules."""
    b, g, r = (bgr[..., i].astype(np.int16) for i in range(3))
    return ((g - np.maximum(r, b)) <= params.green_margin) & (r >= params.dark_red)


def keying_and_support(bgr: np.ndarray, depth_mm: np.ndarray, calib: CameraCalibration,
                       params: KeyingParams = KeyingParams(), support_grow_px: int = 2
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(`keying_mask`, the depth support alone grown by `support_grow_px` <=
    `params.grow_px` instead), from one depth projection. The support is for
    cleaning a segmenter's mask: it removes what lies on the pad (the
    segmenter's usual spill) but not skin the colour rules would miss."""
    g = min(int(support_grow_px), params.grow_px)
    fine = depth_support(depth_mm, calib, KeyingParams(**{**params.__dict__, "grow_px": g}))
    k = 2 * (params.grow_px - g) + 1
    coarse = cv2.dilate(fine.astype(np.uint8), np.ones((k, k), np.uint8)) > 0 if k > 1 else fine
    return coarse & keying_colour(bgr, params), fine


def box_of_mask(mask: np.ndarray, min_area_px: int = 1) -> np.ndarray | None:
    """Bounding box (4,) float32 (x0, y0, x1, y1, pixel edges) of the largest
    connected component of `mask`, None if it is smaller than `min_area_px`."""
    m = mask.astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return None
    i = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[i, cv2.CC_STAT_AREA] < min_area_px:
        return None
    x, y, w, h = (int(v) for v in stats[i, :4])
    return np.array([x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5], np.float32)


def hand_box_of_keying(keyed: np.ndarray, params: KeyingParams = KeyingParams()) -> np.ndarray | None:
    """The hand box of a keying mask (H, W) bool (`keying_mask`), or None (no hand seen)."""
    m = cv2.morphologyEx(keyed.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    return box_of_mask(m, params.min_area_px)


def rig_hand_box(bgr: np.ndarray, depth_mm: np.ndarray, calib: CameraCalibration,
                 params: KeyingParams = KeyingParams()) -> np.ndarray | None:
    """The hand box of one static view by rig keying, or None (no hand seen)."""
    return hand_box_of_keying(keying_mask(bgr, depth_mm, calib, params), params)


class DetectorBoxes:
    """A hand detector ONNX model (interface in the module docstring)."""

    def __init__(self, path: str | Path, min_score: float = 0.3, threads: int = 1):
        from egopressure.init.sam import ort_session

        self.path = Path(path)
        self.sess = ort_session(path, threads)
        inp = self.sess.get_inputs()[0]
        self._input = inp.name
        size = inp.shape[-1]
        self.size = int(size) if isinstance(size, int) else 320
        names = [o.name for o in self.sess.get_outputs()]
        if "boxes" not in names or "scores" not in names:
            raise ValueError(f"{self.path}: detector outputs {names} must include 'boxes' and 'scores'")
        self._outputs = names
        self.min_score = float(min_score)

    def __call__(self, bgr: np.ndarray) -> np.ndarray | None:
        """Best hand box (4,) in image pixels, or None."""
        H, W = bgr.shape[:2]
        s = self.size / max(H, W)
        nh, nw = int(round(H * s)), int(round(W * s))
        x = np.zeros((self.size, self.size, 3), np.float32)
        x[:nh, :nw] = cv2.resize(bgr, (nw, nh), interpolation=cv2.INTER_AREA)[..., ::-1] / 255.0
        out = dict(zip(self._outputs, self.sess.run(None, {self._input: x.transpose(2, 0, 1)[None]})))
        boxes = np.asarray(out["boxes"], np.float64).reshape(-1, 4)
        scores = np.asarray(out["scores"], np.float64).reshape(-1)
        if len(scores) == 0 or scores.max() < self.min_score:
            return None
        b = boxes[int(np.argmax(scores))] / s
        b[[0, 2]] = np.clip(b[[0, 2]], -0.5, W - 0.5)
        b[[1, 3]] = np.clip(b[[1, 3]], -0.5, H - 0.5)
        if b[2] - b[0] < 2 or b[3] - b[1] < 2:
            return None
        return b.astype(np.float32)


__all__ = ["DetectorBoxes", "KeyingParams", "box_of_mask", "color_rays", "hand_box_of_keying", "keying_and_support",
           "keying_colour", "keying_mask", "rig_hand_box"]
