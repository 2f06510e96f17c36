"""Depth -> colour registration of one RGB-D device.

The rig's depth images live in the depth sensor's frame (FORMATS.md). The
render objective compares rendered depth with measured depth in the colour
view, so each valid depth pixel is unprojected with the depth intrinsics
(distortion removed), moved by `DepthToColor`, projected with the colour
intrinsics (distortion applied) and splatted with a z-test (nearest surface
wins). The result is colour-camera z in metres, 0 where nothing landed.
"""

from __future__ import annotations

import cv2
import numpy as np

from egopressure.rig.camera import CameraCalibration, Intrinsics, transform_points


def depth_pixel_rays(intr: Intrinsics) -> np.ndarray:
    """Normalised rays (x/z, y/z, 1) of every depth pixel, (Hd, Wd, 3), distortion removed."""
    v, u = np.mgrid[0:intr.height, 0:intr.width].astype(np.float64)
    uv = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(uv, intr.K, intr.dist,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)).reshape(-1, 2)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    return rays.reshape(intr.height, intr.width, 3)


def depth_to_points(depth_mm: np.ndarray, intr: Intrinsics, rays: np.ndarray | None = None) -> np.ndarray:
    """Valid depth pixels -> points in the depth sensor frame, (N, 3) metres."""
    if depth_mm.shape != (intr.height, intr.width):
        raise ValueError(f"depth image is {depth_mm.shape}, depth intrinsics say {(intr.height, intr.width)}")
    rays = depth_pixel_rays(intr) if rays is None else rays
    valid = depth_mm > 0
    z = depth_mm[valid].astype(np.float64) / 1000.0
    return rays[valid] * z[:, None]


def register_depth_to_color(depth_mm: np.ndarray, calib: CameraCalibration,
                            rays: np.ndarray | None = None, splat: int = 2) -> np.ndarray:
    """Depth image (Hd, Wd) uint16 mm in the depth frame -> (H, W) float32
    colour-camera z in metres (0 = no measurement).

    `splat` grows each point to a splat x splat footprint (the depth sensor is
    coarser than the colour camera), the nearest z winning. `rays` may be
    precomputed with `depth_pixel_rays(calib.depth)`."""
    color = calib.color
    pts = depth_to_points(depth_mm, calib.depth, rays)
    out = np.zeros((color.height, color.width), np.float32)
    if len(pts) == 0:
        return out
    R, T = calib.depth_to_color[:3, :3], calib.depth_to_color[:3, 3]
    pc = transform_points(R, T, pts)
    pc = pc[pc[:, 2] > 1e-3]
    uv, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), color.K, color.dist)
    uv = uv.reshape(-1, 2)
    z = pc[:, 2].astype(np.float32)
    # Nearest-first ordering: later (farther) writes never overwrite nearer ones.
    order = np.argsort(-z)
    uv, z = uv[order], z[order]
    base = np.floor(uv + 0.5).astype(np.int64) - (splat - 1) // 2
    for dy in range(splat):
        for dx in range(splat):
            x, y = base[:, 0] + dx, base[:, 1] + dy
            ok = (x >= 0) & (x < color.width) & (y >= 0) & (y < color.height)
            # Assignment with repeated indices keeps the last value: the nearest.
            cur = out[y[ok], x[ok]]
            zz = z[ok]
            keep = (cur == 0) | (zz < cur)
            out[y[ok][keep], x[ok][keep]] = zz[keep]
    return out
