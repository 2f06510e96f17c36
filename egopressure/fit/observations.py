"""Hand-centred crops of the observations: what the render objective compares with.

For each timeline frame t and static view v the fitting works on a square
crop around the init box, undistorted into an ideal pinhole camera (the
renderer has no lens distortion):

- the crop square is laid out in *ideal* (undistorted) pixels of the colour
  camera: centre and side L = crop_margin x the box's longer side;
- rendered at S x S pixels, its intrinsics are K_crop = [[fx s, 0,
  (cx - x0 + 0.5) s - 0.5], [0, fy s, (cy - y0 + 0.5) s - 0.5], [0, 0, 1]] with
  s = S / L and (x0, y0) the square's top-left corner (pixel-corner units);
- colour and the SAM-style mask are resampled by `cv2.remap` through
  `cv2.initUndistortRectifyMap(K, dist, None, K_native, ...)` at native scale
  (S = L) and area-averaged down to S;
- measured depth is registered straight into the crop: depth pixels are
  unprojected (depth intrinsics, distortion removed), moved by DepthToColor,
  projected with K_crop and splatted with a z-test (nearest wins), so the
  target is the measured depth registered to the colour view, in the same
  undistorted pinhole geometry;
- the scene obstacles' depth D_o per crop is pre-rendered for depth culling.

Targets (paper, supplementary "Render Objective"): M_gt the mask, I_gt =
I_in x M_gt, D_gt = D_in x M_gt; `depth_valid` marks the pixels where L_D is
evaluated (outside the mask, or inside it with a depth measurement).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from egopressure.assets import DEFAULT_OBSTACLE_BOXES, Box
from egopressure.fit.config import RenderObjectiveConfig
from egopressure.fit.inputs import InitEstimate
from egopressure.io.frames import SequenceFrames
from egopressure.render.cameras import PinholeCameras
from egopressure.rig.camera import STATIC_TOKENS, undistort_pixels
from egopressure.rig.registration import depth_pixel_rays

MIN_CROP_SIDE_PX = 24.0


@dataclass(frozen=True)
class CropWindow:
    """The crop square of one (frame, view) in ideal colour pixels: top-left
    corner (x0, y0) and side L (pixel-corner units)."""

    x0: float
    y0: float
    side: float

    def K(self, K: np.ndarray, size: int) -> np.ndarray:
        """(3, 3) intrinsics of the crop rendered at size x size pixels."""
        s = size / self.side
        return np.array([[K[0, 0] * s, 0.0, (K[0, 2] - self.x0 + 0.5) * s - 0.5],
                         [0.0, K[1, 1] * s, (K[1, 2] - self.y0 + 0.5) * s - 0.5],
                         [0.0, 0.0, 1.0]])

    @property
    def native_size(self) -> int:
        return int(np.ceil(self.side))


@dataclass
class FrameViews:
    """A batch's observations at one crop size S (B frames, N = 7 views), torch.

    K (B, N, 3, 3) crop intrinsics; R (B, N, 3, 3), T (B, N, 3) world ->
    colour, metres; valid (B, N) bool usable views; mask (B, N, S, S) in [0, 1];
    image (B, N, S, S, 3) RGB in [0, 1], masked; depth (B, N, S, S) metres,
    masked, 0 = none; depth_valid (B, N, S, S) bool; obstacle (B, N, S, S)
    metres (+inf = none) or None; frames (B,) timeline indices."""

    frames: np.ndarray
    K: Tensor
    R: Tensor
    T: Tensor
    valid: Tensor
    mask: Tensor
    image: Tensor
    depth: Tensor
    depth_valid: Tensor
    obstacle: Tensor | None

    @property
    def size(self) -> int:
        return int(self.mask.shape[-1])

    def cameras(self) -> PinholeCameras:
        return PinholeCameras(self.K, self.R, self.T, (self.size, self.size))

    def select(self, idx) -> "FrameViews":
        """A subset of the frames."""
        return FrameViews(self.frames[idx], self.K[idx], self.R[idx], self.T[idx], self.valid[idx], self.mask[idx],
                          self.image[idx], self.depth[idx], self.depth_valid[idx],
                          None if self.obstacle is None else self.obstacle[idx])


def depth_points_in_color(depth_mm: np.ndarray, calib, rays: np.ndarray, roi: tuple[int, int, int, int] | None = None
                          ) -> np.ndarray:
    """Valid depth pixels (optionally inside `roi` = (c0, c1, r0, r1) of the
    depth image) -> points in the colour camera frame, (N, 3) metres."""
    if roi is not None:
        c0, c1, r0, r1 = roi
        d = depth_mm[r0:r1, c0:c1]
        rays = rays[r0:r1, c0:c1]
    else:
        d = depth_mm
    valid = d > 0
    z = d[valid].astype(np.float64) / 1000.0
    pts = rays[valid] * z[:, None]
    d2c = calib.depth_to_color
    pc = pts @ d2c[:3, :3].T + d2c[:3, 3]
    return pc[pc[:, 2] > 1e-3]


def splat_depth(points_cam: np.ndarray, K_crop: np.ndarray, size: int, splat: int) -> np.ndarray:
    """Colour-camera points (N, 3) metres -> (size, size) float32 z-buffer in
    the pinhole crop K_crop (nearest wins, each point covers splat x splat
    pixels), 0 = none."""
    out = np.zeros(size * size, np.float32)
    if len(points_cam) == 0:
        return out.reshape(size, size)
    z = points_cam[:, 2]
    u = K_crop[0, 0] * points_cam[:, 0] / z + K_crop[0, 2]
    v = K_crop[1, 1] * points_cam[:, 1] / z + K_crop[1, 2]
    lo = -((splat - 1) // 2)
    keep = (u > lo - 1.5) & (u < size - lo + 0.5) & (v > lo - 1.5) & (v < size - lo + 0.5)
    u, v, z = u[keep], v[keep], z[keep].astype(np.float32)
    order = np.argsort(-z, kind="stable")  # far first: later (nearer) writes win
    u, v, z = u[order], v[order], z[order]
    bu = np.floor(u + 0.5).astype(np.int64) + lo
    bv = np.floor(v + 0.5).astype(np.int64) + lo
    for dy in range(splat):
        for dx in range(splat):
            x, y = bu + dx, bv + dy
            m = (x >= 0) & (x < size) & (y >= 0) & (y < size)
            out[y[m] * size + x[m]] = z[m]
    return out.reshape(size, size)


def obstacle_depth_raycast(boxes: np.ndarray, K: np.ndarray, R: np.ndarray, T: np.ndarray, size: int) -> np.ndarray:
    """Depth D_o (camera z, metres; +inf = none) of axis-aligned boxes
    (M, 2, 3) world metres seen by pinhole crops K, R, T ((..., 3, 3), (..., 3))
    at size x size pixels, (..., size, size) float32. Exact ray-box (slab)
    intersection per pixel centre, the pre-render for depth culling."""
    lead = K.shape[:-2]
    K = K.reshape(-1, 3, 3)
    R = R.reshape(-1, 3, 3)
    T = T.reshape(-1, 3)
    j, i = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64))
    pix = np.stack([j, i, np.ones_like(j)], -1).reshape(-1, 3)  # OpenCV pixel centres
    out = np.full((len(K), size * size), np.inf)
    for c in range(len(K)):
        d_cam = pix @ np.linalg.inv(K[c]).T  # z = 1: the ray parameter is the camera depth
        d = d_cam @ R[c]  # world direction (R^T d)
        o = -R[c].T @ T[c]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            for lo, hi in np.asarray(boxes, np.float64):
                t1, t2 = (lo - o) * inv, (hi - o) * inv
                tn = np.nanmax(np.minimum(t1, t2), axis=1)
                tf = np.nanmin(np.maximum(t1, t2), axis=1)
                hit = (tf >= np.maximum(tn, 0)) & (tn > 0)
                out[c] = np.where(hit & (tn < out[c]), tn, out[c])
    return out.reshape(*lead, size, size).astype(np.float32)


class ObservationSource:
    """Builds `FrameViews` for batches of timeline frames from the
    synchronised frames and the init stage (see the module docstring).
    Per-frame crops at native scale are cached for the lifetime of the object.
    `obstacle_boxes`: the scene obstacles of depth culling (`assets.obstacle_boxes`), world metres."""

    def __init__(self, frames: SequenceFrames, init: InitEstimate, cfg: RenderObjectiveConfig,
                 device: torch.device | str = "cpu", obstacle_boxes: tuple[Box, ...] = DEFAULT_OBSTACLE_BOXES,
                 dtype=torch.float32, cache_frames: int = 64):
        self.frames, self.init, self.cfg = frames, init, cfg
        self.obstacle_boxes = tuple(obstacle_boxes)
        self.device, self.dtype = torch.device(device), dtype
        self.tokens = STATIC_TOKENS
        calib = frames.calibration
        self._calib = [calib[t] for t in self.tokens]
        self._rays = [depth_pixel_rays(c.depth) for c in self._calib]
        if len(init) != len(frames):
            raise ValueError(f"init has {len(init)} frames but the sync timeline has {len(frames)} "
                             f"({init.path})")
        self._native: dict[tuple[int, int], dict | None] = {}
        self._cache_frames = cache_frames

    def __len__(self) -> int:
        return len(self.frames)

    # -- which views are usable ------------------------------------------------

    def usable_views(self) -> np.ndarray:
        """(T, V) bool: the camera has a frame, init kept a mask of at least
        `min_mask_pixels` there, and the view is one of `cfg.views` (init's
        `mask_views` or its triangulation inliers `views_used`)."""
        T = len(self.frames)
        present = np.array([[self.frames.has(t, tok) for tok in self.tokens] for t in range(T)])
        big = self.init.mask_pixels >= self.cfg.min_mask_pixels
        kept = self.init.mask_views if self.cfg.views == "masked" else self.init.views_used
        return present & big & kept

    # -- crops ---------------------------------------------------------------------

    def window(self, t: int, v: int) -> CropWindow | None:
        """The crop square of frame t, view v (None without box and mask)."""
        intr = self._calib[v].color
        box = self.init.boxes[t, v]
        if not np.all(np.isfinite(box)):
            m = self.init.mask(t, v)
            ys, xs = np.nonzero(m)
            if len(xs) == 0:
                return None
            box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)
        x0, y0, x1, y1 = box
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [(x0 + x1) / 2, y0], [(x0 + x1) / 2, y1],
                            [x0, (y0 + y1) / 2], [x1, (y0 + y1) / 2]], np.float64)
        ideal = undistort_pixels(corners, intr)
        lo, hi = ideal.min(0), ideal.max(0)
        side = max(float((hi - lo).max()) * self.cfg.crop_margin, MIN_CROP_SIDE_PX)
        c = (lo + hi) / 2
        return CropWindow(float(c[0] - side / 2), float(c[1] - side / 2), side)

    def native(self, t: int, v: int) -> dict | None:
        """Native-scale crop of frame t, view v: {"window", "K" (3, 3), "image"
        (L, L, 3) float RGB [0, 1], "mask" (L, L) float [0, 1]} or None if the
        view is unusable."""
        key = (t, v)
        if key in self._native:
            return self._native[key]
        if len(self._native) > self._cache_frames * len(self.tokens):
            self._native.clear()
        out = None
        tok = self.tokens[v]
        if self.frames.has(t, tok):
            win = self.window(t, v)
            if win is not None:
                calib = self._calib[v]
                L = win.native_size
                Kc = win.K(calib.color.K, L)
                m1, m2 = cv2.initUndistortRectifyMap(calib.color.K, calib.color.dist, None, Kc, (L, L), cv2.CV_32FC1)
                bgr = self.frames.color(t, tok)
                img = cv2.remap(bgr, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                mask = cv2.remap(self.init.mask(t, v).astype(np.float32), m1, m2, cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT)
                pts = depth_points_in_color(self.frames.depth(t, tok), calib, self._rays[v], self._depth_roi(v, win))
                out = {"window": win, "image": img[..., ::-1].astype(np.float32) / 255.0, "mask": mask, "points": pts}
        self._native[key] = out
        return out

    def _depth_roi(self, v: int, win: CropWindow, near: float = 0.15, far: float = 2.5) -> tuple[int, int, int, int]:
        """Depth-image pixel range that can land in the crop window: the window
        corners unprojected at `near` and `far` metres, projected into the
        depth sensor (with its distortion), grown by 4 pixels."""
        calib = self._calib[v]
        Kc = calib.color.K
        x0, y0, L = win.x0 - 0.5, win.y0 - 0.5, win.side
        uv = np.array([[x0, y0], [x0 + L, y0], [x0, y0 + L], [x0 + L, y0 + L]])
        rays = np.concatenate([(uv - Kc[:2, 2]) / np.diag(Kc)[:2], np.ones((4, 1))], 1)
        pts = np.concatenate([rays * near, rays * far])
        c2d = np.linalg.inv(calib.depth_to_color)
        pd = pts @ c2d[:3, :3].T + c2d[:3, 3]
        uvd, _ = cv2.projectPoints(pd, np.zeros(3), np.zeros(3), calib.depth.K, calib.depth.dist)
        uvd = uvd.reshape(-1, 2)
        W, H = calib.depth.width, calib.depth.height
        c0, r0 = np.floor(uvd.min(0) - 4).astype(int)
        c1, r1 = np.ceil(uvd.max(0) + 5).astype(int)
        return max(0, min(c0, W)), max(0, min(c1, W)), max(0, min(r0, H)), max(0, min(r1, H))

    def crop(self, t: int, v: int, size: int | None) -> dict | None:
        """One view at crop size `size` (None: native): {"K", "image" (S, S, 3)
        masked, "mask" (S, S), "depth" (S, S) masked metres, "depth_valid"}."""
        nat = self.native(t, v)
        if nat is None:
            return None
        win = nat["window"]
        S = win.native_size if size is None else int(size)
        calib = self._calib[v]
        Kc = win.K(calib.color.K, S)
        if S == win.native_size:
            img, mask = nat["image"], nat["mask"]
        else:
            img = cv2.resize(nat["image"], (S, S), interpolation=cv2.INTER_AREA)
            mask = cv2.resize(nat["mask"], (S, S), interpolation=cv2.INTER_AREA)
        mask = np.clip(mask, 0.0, 1.0)
        splat = max(1, int(round(Kc[0, 0] / calib.depth.fx)))
        depth = splat_depth(nat["points"], Kc, S, splat)
        hand = mask > 0.5
        depth_valid = ~hand | (depth > 0)
        return {"K": Kc, "image": img * mask[..., None], "mask": mask, "depth": depth * hand,
                "depth_valid": depth_valid}

    def batch(self, frames: np.ndarray | list[int], size: int | None, usable: np.ndarray | None = None,
              obstacles: bool | None = None) -> FrameViews:
        """`FrameViews` of `frames` at crop side `size` (None: each view's
        native size, only for a single frame). `usable` (B, V) bool restricts
        the views (default: `usable_views`)."""
        frames = np.asarray(frames, dtype=np.int64)
        B, V = len(frames), len(self.tokens)
        if size is None and B != 1:
            raise ValueError("native-size crops differ per view: batch(size=None) takes one frame")
        use = self.usable_views()[frames] if usable is None else np.asarray(usable, bool)
        crops = [[self.crop(int(t), v, size) if use[b, v] else None for v in range(V)] for b, t in enumerate(frames)]
        if size is None:
            S = max([c["mask"].shape[0] for c in crops[0] if c is not None], default=8)
            crops = [[self.crop(int(frames[0]), v, S) if c is not None else None for v, c in enumerate(crops[0])]]
        else:
            S = int(size)
        K = np.zeros((B, V, 3, 3))
        R = np.zeros((B, V, 3, 3))
        T = np.zeros((B, V, 3))
        valid = np.zeros((B, V), bool)
        mask = np.zeros((B, V, S, S), np.float32)
        image = np.zeros((B, V, S, S, 3), np.float32)
        depth = np.zeros((B, V, S, S), np.float32)
        dvalid = np.ones((B, V, S, S), bool)
        for b in range(B):
            for v in range(V):
                c = crops[b][v]
                R[b, v], T[b, v] = self._calib[v].R, self._calib[v].T
                if c is None:
                    K[b, v] = np.array([[S, 0, S / 2], [0, S, S / 2], [0, 0, 1.0]])
                    continue
                valid[b, v] = True
                K[b, v] = c["K"]
                mask[b, v], image[b, v], depth[b, v], dvalid[b, v] = c["mask"], c["image"], c["depth"], c["depth_valid"]
        dev, dt = self.device, self.dtype
        tt = lambda a, d=dt: torch.as_tensor(a, dtype=d, device=dev)  # noqa: E731
        views = FrameViews(frames, tt(K), tt(R), tt(T), torch.as_tensor(valid, device=dev), tt(mask), tt(image),
                           tt(depth), torch.as_tensor(dvalid, device=dev), None)
        use_obstacles = self.cfg.depth_culling if obstacles is None else obstacles
        if use_obstacles and self.obstacle_boxes:
            views.obstacle = tt(obstacle_depth_raycast(np.array(self.obstacle_boxes), K, R, T, S))
        return views


__all__ = ["CropWindow", "FrameViews", "ObservationSource", "depth_points_in_color", "obstacle_depth_raycast",
           "splat_depth"]
