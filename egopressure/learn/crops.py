"""Crop cameras and the image-projected pressure of the benchmarks.

A network input is a square crop seen by a *virtual pinhole camera* that
shares the rig camera's centre: its optical axis goes through the crop centre
(so the crop is perspective-correct, as HaMeR's are), it may be rotated about
that axis (augmentation), its focal length makes the crop side S pixels, and it
has no lens distortion (the distorted recording is resampled through
`cv2.initUndistortRectifyMap`). With `R_v` the rotation from the rig camera to
the virtual one:

    crop camera: K_crop (3, 3), world -> crop camera  R_crop = R_v R,  T_crop = R_v T   (metres)

so keypoints, vertices and the pad project into the crop exactly, and the
differentiable renderer (`egopressure.render.PinholeCameras`, no distortion)
renders into it directly.

Image-projected pressure (ALGORITHMS.md, "Pad -> image projection"): project
the 4 pad corners with the camera's pose, `cv2.findHomography` to the grid
corners, `cv2.warpPerspective` of the kPa grid. Grid corners (col, row) are
cell edges; the kPa array has cell (r, c) at array coordinate (c, r), so the
homography maps array coordinates = corner coordinates - 0.5.

Pixel convention everywhere: OpenCV's (centre of pixel (0, 0) at (0, 0)).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from egopressure.rig.camera import Intrinsics, project_points, transform_points
from egopressure.rig.pad import GRID_COLS, GRID_ROWS, grid_corners, pad_corners_world


def pad_to_image_homography(R: np.ndarray, T: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(3, 3) homography from kPa-grid array coordinates (x = column, y = row,
    cell centres at integers) to image pixels, from the 4 projected pad corners
    (with the camera's distortion, if any) and `cv2.findHomography`."""
    uv = project_points(pad_corners_world(), R, T, intr)
    src = grid_corners() - 0.5
    H, _ = cv2.findHomography(src.astype(np.float64), uv.astype(np.float64))
    if H is None:
        raise ValueError("pad_to_image_homography: degenerate pad projection (the pad is edge-on or behind the camera)")
    return H


def pressure_image(kpa_grid: np.ndarray, R: np.ndarray, T: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """The pad's pressure seen by a camera: (105, 185) kPa grid -> (H, W) float32
    kPa image of `intr`'s size (0 outside the pad), bilinear."""
    kpa = np.asarray(kpa_grid, np.float32)
    if kpa.shape != (GRID_ROWS, GRID_COLS):
        raise ValueError(f"pressure_image: kPa grid must be ({GRID_ROWS}, {GRID_COLS}), got {kpa.shape}")
    H = pad_to_image_homography(R, T, intr)
    return cv2.warpPerspective(kpa, H, (intr.width, intr.height), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def _rotation_to_z(d: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector d (3,) to +z (0, 0, 1)."""
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(d, z)
    s = np.linalg.norm(axis)
    c = float(np.dot(d, z))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    rvec = axis / s * np.arctan2(s, c)
    return cv2.Rodrigues(rvec)[0]


@dataclass(frozen=True)
class CropCamera:
    """A virtual pinhole camera of a square crop (see the module docstring).

    - `K` (3, 3) crop intrinsics, pixels; `size` S (crop is S x S);
    - `R_v` (3, 3): rig camera frame -> crop camera frame (same centre);
    - `R`, `T`: world -> crop camera, metres;
    - `source`: the rig camera's intrinsics (with distortion)."""

    K: np.ndarray
    size: int
    R_v: np.ndarray
    R: np.ndarray
    T: np.ndarray
    source: Intrinsics

    @property
    def intrinsics(self) -> Intrinsics:
        """The crop as an `Intrinsics` (no distortion)."""
        K = self.K
        return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), self.size, self.size)

    def world_to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 3) world metres -> (N, 3) crop-camera metres."""
        return transform_points(self.R, self.T, points_world)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world metres -> crop pixels (N, 2) and camera depth (N,) metres."""
        p = self.world_to_camera(points_world)
        return self.project_camera(p)

    def project_camera(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Crop-camera points (N, 3) metres -> pixels (N, 2) and depth (N,)."""
        p = np.asarray(points_cam, np.float64)
        z = p[:, 2]
        safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
        uv = (p[:, :2] / safe[:, None]) * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        return uv, z

    def remap_tables(self) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap tables (S, S) float32 from crop pixels to source-image pixels."""
        return cv2.initUndistortRectifyMap(self.source.K, self.source.dist, self.R_v, self.K, (self.size, self.size),
                                           cv2.CV_32FC1)

    def crop_image(self, image: np.ndarray, maps=None, interpolation: int = cv2.INTER_LINEAR,
                   border_value=0) -> np.ndarray:
        """Resample a source-camera image (H, W[, C]) into the crop (S, S[, C])."""
        mx, my = maps if maps is not None else self.remap_tables()
        return cv2.remap(image, mx, my, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=border_value)

    def valid_mask(self, maps=None) -> np.ndarray:
        """(S, S) bool: crop pixels whose source lies inside the source image."""
        mx, my = maps if maps is not None else self.remap_tables()
        w, h = self.source.width, self.source.height
        return (mx >= -0.5) & (mx <= w - 0.5) & (my >= -0.5) & (my <= h - 0.5)

    def pressure(self, kpa_grid: np.ndarray) -> np.ndarray:
        """(S, S) float32 kPa: the pad pressure projected into the crop (pad homography)."""
        return pressure_image(kpa_grid, self.R, self.T, self.intrinsics)

    def pad_polygon(self, grow_m: float = 0.0) -> np.ndarray:
        """(4, 2) crop pixels of the sensing rectangle's corners grown by `grow_m` metres."""
        c = pad_corners_world().copy()
        c[:, 0] += np.sign(c[:, 0]) * grow_m
        c[:, 1] += np.sign(c[:, 1]) * grow_m
        uv, _ = self.project(c)
        return uv


def crop_camera(source: Intrinsics, R: np.ndarray, T: np.ndarray, center_px: np.ndarray, side_px: float,
                size: int, rotation_rad: float = 0.0) -> CropCamera:
    """The crop camera looking through `center_px` (undistorted source pixels,
    (2,)) whose S-pixel crop spans `side_px` source pixels around it, rotated
    by `rotation_rad` about its optical axis (counter-clockwise in the image)."""
    if side_px <= 0 or size <= 0:
        raise ValueError(f"crop_camera: side_px ({side_px}) and size ({size}) must be > 0")
    K = source.K
    ray = np.linalg.solve(K, np.array([center_px[0], center_px[1], 1.0]))
    R_look = _rotation_to_z(ray)
    c, s = np.cos(rotation_rad), np.sin(rotation_rad)
    Rz = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    R_v = Rz @ R_look
    scale = size / float(side_px)
    Kc = np.array([[source.fx * scale, 0.0, size / 2 - 0.5], [0.0, source.fy * scale, size / 2 - 0.5],
                   [0.0, 0.0, 1.0]])
    return CropCamera(Kc, int(size), R_v, R_v @ np.asarray(R, np.float64), R_v @ np.asarray(T, np.float64), source)


def undistorted_projection(points_world: np.ndarray, R: np.ndarray, T: np.ndarray, intr: Intrinsics
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole (undistorted) pixels (N, 2) and depth (N,) of world points."""
    p = transform_points(R, T, points_world)
    z = p[:, 2]
    safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
    return p[:, :2] / safe[:, None] * [intr.fx, intr.fy] + [intr.cx, intr.cy], z


def hand_window(vertices_world: np.ndarray, R: np.ndarray, T: np.ndarray, intr: Intrinsics,
                margin: float) -> tuple[np.ndarray, float]:
    """Hand-centred window: centre (2,) and side of the square `margin` x the
    longer side of the hand's undistorted bounding box, source pixels."""
    uv, z = undistorted_projection(vertices_world, R, T, intr)
    uv = uv[z > 1e-3]
    if len(uv) == 0:
        raise ValueError("hand_window: the hand is behind the camera")
    lo, hi = uv.min(0), uv.max(0)
    return (lo + hi) / 2, float(max(hi - lo) * margin)


def pad_window(R: np.ndarray, T: np.ndarray, intr: Intrinsics, margin: float) -> tuple[np.ndarray, float]:
    """Pad-centred window: around the projected sensing rectangle (undistorted)."""
    uv, z = undistorted_projection(pad_corners_world(), R, T, intr)
    if (z <= 1e-3).any():
        raise ValueError("pad_window: the pad is behind the camera")
    lo, hi = uv.min(0), uv.max(0)
    return (lo + hi) / 2, float(max(hi - lo) * margin)


__all__ = ["CropCamera", "crop_camera", "hand_window", "pad_to_image_homography", "pad_window", "pressure_image",
           "undistorted_projection"]
