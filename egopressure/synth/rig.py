"""The synthetic rig: eight Azure-Kinect-like RGB-D devices around the pad.

- 7 static devices on the upper hemisphere around the pad (0.4-0.65 m from the
  pad centre, varied azimuths and elevations, none overhead), all looking at
  the hand's workspace above the pad;
- 1 head-mounted device (token "d") on the participant's side (+y in the
  world: the participant sits at +y and sees world x to the right, so the far
  pad edge, y = -0.069 m, is at the top of the egocentric image).

Every device has a colour camera and a depth/IR sensor with real-rig-like
intrinsics scaled down (same aspect and field of view), mild OpenCV
distortion, and a `DepthToColor` transform (the depth sensor sits ~32 mm from
the colour camera and is tilted ~6 degrees, as on the Azure Kinect).

`SensorModel` precomputes, per sensor, the *sampling map*: the ideal
(undistorted) pinhole coordinates of every pixel centre of the distorted image
(the distorted pixel grid pushed through OpenCV's `undistortPoints`, refined by
Newton steps to ~1e-9 px). This is the map a `cv2.remap` from an ideal pinhole
render would use; instead of rendering the ideal image and resampling it, the
renderers evaluate the scene exactly at those sample positions (the
rasterizer tests the ideal-plane triangles at them, the planar scene is
ray-cast along them). Colour, depth, IR and masks are thus all consistently
distorted, without the half-pixel blur and the depth mixing at silhouettes
that interpolating an ideal render would add: a pixel of a written image, and
of a ground-truth mask, is exactly the ray through its centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from egopressure.rig.camera import (
    CAMERA_TOKENS, EGO_TOKEN, STATIC_TOKENS, CameraCalibration, Intrinsics, RigCalibration, look_at,
    rt_to_matrix,
)

# Real-rig sensors (Azure Kinect): colour 2560 x 1440 (static) and 1920 x 1080
# (head-mounted), ~90 deg horizontal FOV; depth NFOV unbinned 640 x 576.
REAL_STATIC_COLOR_SIZE = (2560, 1440)
"""(width, height) of the static colour cameras on the real rig, pixels."""
REAL_EGO_COLOR_SIZE = (1920, 1080)
"""(width, height) of the head-mounted colour camera on the real rig, pixels."""
REAL_COLOR_HFOV_DEG = 90.0
"""Horizontal field of view of the Azure Kinect colour camera, degrees."""
REAL_DEPTH_SIZE = (640, 576)
"""(width, height) of the depth/IR sensor (NFOV unbinned), pixels."""
REAL_DEPTH_FOCAL_PX = 504.0
"""Focal length of the NFOV unbinned depth sensor, pixels (~252 px at scale 1/2)."""

WORKSPACE_CENTRE = np.array([0.0, 0.01, -0.045])
"""World point (metres) the static cameras look at: the hand's workspace above the pad."""


def opencv_distort(xn: np.ndarray, yn: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's rational + tangential distortion of normalised coordinates.

    `xn`, `yn` (...) are X/Z and Y/Z; `dist` (8,) is (k1, k2, p1, p2, k3, k4,
    k5, k6). Returns distorted normalised coordinates (same shapes)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = (float(v) for v in dist)
    r2 = xn * xn + yn * yn
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
    return xd, yd


def project_camera_points(p_cam: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (..., 3) metres -> (ideal (..., 2), distorted (..., 2)) pixels.

    Ideal pixels are the pinhole projection with the same K (no distortion);
    distorted pixels are what `cv2.projectPoints` gives. Points need Z > 0."""
    z = p_cam[..., 2]
    xn = p_cam[..., 0] / z
    yn = p_cam[..., 1] / z
    ideal = np.stack([intr.fx * xn + intr.cx, intr.fy * yn + intr.cy], axis=-1)
    xd, yd = opencv_distort(xn, yn, intr.dist)
    dist = np.stack([intr.fx * xd + intr.cx, intr.fy * yd + intr.cy], axis=-1)
    return ideal, dist


@dataclass(frozen=True, eq=False)
class SensorModel:
    """One sensor (a colour camera or a depth/IR sensor) and its sampling map.

    - `intr`: the sensor's intrinsics (distorted image size and coefficients);
    - `ideal` (H, W, 2) float64: ideal pinhole pixel coordinates of the centre
      of every distorted pixel (u = column, v = row);
    - `rays` (H, W, 3) float64: the camera-frame ray through every pixel centre,
      scaled to Z = 1 (so a point at camera depth Z is `Z * rays`).
    """

    intr: Intrinsics
    ideal: np.ndarray
    rays: np.ndarray

    @staticmethod
    def build(intr: Intrinsics) -> "SensorModel":
        """Precompute the sampling map by undistorting the distorted pixel grid."""
        H, W = intr.height, intr.width
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        target = np.stack([u, v], axis=-1).reshape(-1, 2)
        ideal = _undistort_pixels(target, intr)
        # Newton refinement where OpenCV's fixed-point iteration has not converged (strong distortion).
        for _ in range(3):
            if _distort_residual(ideal, target, intr) < 1e-8:
                break
            ideal = _newton_undistort_step(ideal, target, intr)
        ideal = ideal.reshape(H, W, 2)
        rays = np.stack([(ideal[..., 0] - intr.cx) / intr.fx, (ideal[..., 1] - intr.cy) / intr.fy,
                         np.ones((H, W))], axis=-1)
        ideal.setflags(write=False)
        rays.setflags(write=False)
        return SensorModel(intr, ideal, rays)

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the distorted image."""
        return self.intr.height, self.intr.width

    @cached_property
    def sample_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo (2,), hi (2,)): bounding box of `ideal`, ideal pixels."""
        flat = self.ideal.reshape(-1, 2)
        return flat.min(axis=0), flat.max(axis=0)

    @cached_property
    def ray_norm(self) -> np.ndarray:
        """(H, W) length of `rays` (range = Z * ray_norm)."""
        return np.linalg.norm(self.rays, axis=-1)

    def project(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) -> (ideal (N, 2), distorted (N, 2)) pixels."""
        return project_camera_points(p_cam, self.intr)

    def ideal_to_distorted(self, ideal: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixels (N, 2) -> distorted pixels (N, 2)."""
        i = self.intr
        xd, yd = opencv_distort((ideal[:, 0] - i.cx) / i.fx, (ideal[:, 1] - i.cy) / i.fy, i.dist)
        return np.stack([i.fx * xd + i.cx, i.fy * yd + i.cy], axis=-1)


def _undistort_pixels(uv: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Distorted pixels (N, 2) -> ideal pixels (N, 2) of the same K (OpenCV's
    iterative undistortion run to convergence)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)
    out = cv2.undistortPoints(np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2), intr.K, intr.dist,
                              None, intr.K, criteria=crit)
    return out.reshape(-1, 2)


def _distort_residual(ideal: np.ndarray, target: np.ndarray, intr: Intrinsics) -> float:
    """max |distort(ideal) - target|, pixels."""
    xd, yd = opencv_distort((ideal[:, 0] - intr.cx) / intr.fx, (ideal[:, 1] - intr.cy) / intr.fy, intr.dist)
    return float(max(np.abs(intr.fx * xd + intr.cx - target[:, 0]).max(),
                     np.abs(intr.fy * yd + intr.cy - target[:, 1]).max()))


def _newton_undistort_step(ideal: np.ndarray, target: np.ndarray, intr: Intrinsics, h: float = 1e-4) -> np.ndarray:
    """One Newton step on distort(ideal) = target (pixels, (N, 2)); numeric Jacobian."""
    def dist_px(p):
        xn = (p[:, 0] - intr.cx) / intr.fx
        yn = (p[:, 1] - intr.cy) / intr.fy
        xd, yd = opencv_distort(xn, yn, intr.dist)
        return np.stack([intr.fx * xd + intr.cx, intr.fy * yd + intr.cy], axis=-1)

    f = dist_px(ideal) - target
    jx = (dist_px(ideal + [h, 0]) - dist_px(ideal - [h, 0])) / (2 * h)
    jy = (dist_px(ideal + [0, h]) - dist_px(ideal - [0, h])) / (2 * h)
    a, b, c, d = jx[:, 0], jy[:, 0], jx[:, 1], jy[:, 1]
    det = a * d - b * c
    dx = (d * f[:, 0] - b * f[:, 1]) / det
    dy = (-c * f[:, 0] + a * f[:, 1]) / det
    return ideal - np.stack([dx, dy], axis=-1)


# -- rig construction ----------------------------------------------------------


@dataclass(frozen=True)
class StaticCameraPlacement:
    """Where a static device sits: azimuth (deg, about world z from +x toward
    +y), elevation above the pad plane (deg) and distance from the pad centre (m)."""

    azimuth_deg: float
    elevation_deg: float
    distance_m: float


DEFAULT_STATIC_PLACEMENTS: tuple[StaticCameraPlacement, ...] = (
    StaticCameraPlacement(-90.0, 52.0, 0.55),   # far side, facing the participant
    StaticCameraPlacement(-35.0, 38.0, 0.50),
    StaticCameraPlacement(-145.0, 40.0, 0.52),
    StaticCameraPlacement(15.0, 58.0, 0.46),
    StaticCameraPlacement(165.0, 33.0, 0.60),
    StaticCameraPlacement(60.0, 66.0, 0.45),    # participant's side, high
    StaticCameraPlacement(125.0, 46.0, 0.62),
)
"""Nominal placements of static cameras 1..7 (jittered per rig seed)."""


def _intrinsics(width: int, height: int, focal: float, rng: np.random.Generator, dist_scale: float,
                k1_range: tuple[float, float]) -> Intrinsics:
    """Full-resolution intrinsics with per-device variation and mild distortion."""
    f = focal * (1 + rng.uniform(-0.008, 0.008))
    fy = f * (1 + rng.uniform(-0.002, 0.002))
    cx = (width - 1) / 2 + rng.uniform(-0.006, 0.006) * width
    cy = (height - 1) / 2 + rng.uniform(-0.008, 0.008) * height
    k1 = rng.uniform(*k1_range) * dist_scale
    k2 = rng.uniform(-0.01, 0.03) * dist_scale
    p1, p2 = rng.uniform(-4e-4, 4e-4, 2) * dist_scale
    k3 = rng.uniform(-0.004, 0.004) * dist_scale
    return Intrinsics(f, fy, cx, cy, width, height, np.array([k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]))


def _depth_to_color(rng: np.random.Generator) -> np.ndarray:
    """(4, 4) depth sensor -> colour camera: ~32 mm baseline, ~6 deg tilt (Azure Kinect)."""
    ax = np.deg2rad(-6.0 + rng.uniform(-0.4, 0.4))
    ay = np.deg2rad(rng.uniform(-0.3, 0.3))
    az = np.deg2rad(rng.uniform(-0.3, 0.3))
    R, _ = cv2.Rodrigues(np.array([ax, ay, az]))
    t = np.array([-0.032, -0.002, 0.004]) + rng.uniform(-0.0008, 0.0008, 3)
    return rt_to_matrix(R, t)


def upright_look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, -1.0]),
                    roll_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera (R, T) of an OpenCV camera at `eye` looking at `target`
    (metres) with `up` (world) pointing up in the image (-v), then rolled by
    `roll_rad` about the optical axis.

    Built on `egopressure.rig.camera.look_at`; the result is checked and turned
    by 180 degrees about the optical axis if the image would be upside down
    (that helper's x axis is cross(z, -up), which puts `up` at the bottom)."""
    R, _ = look_at(eye, target, up)
    if R[1] @ np.asarray(up, dtype=np.float64) > 0:  # image-down axis points along `up`
        R = np.diag([-1.0, -1.0, 1.0]) @ R
    if roll_rad:
        c, s = np.cos(roll_rad), np.sin(roll_rad)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    eye = np.asarray(eye, dtype=np.float64)
    return R, -R @ eye


def static_camera_pose(placement: StaticCameraPlacement, target: np.ndarray = WORKSPACE_CENTRE
                       ) -> tuple[np.ndarray, np.ndarray]:
    """World -> colour (R (3, 3), T (3,) metres) of a static camera at `placement`
    looking at `target` (world metres), upright (world -z up in the image)."""
    az, el = np.deg2rad(placement.azimuth_deg), np.deg2rad(placement.elevation_deg)
    eye = placement.distance_m * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    return upright_look_at(eye, target)


def make_rig_calibration(seed: int, color_scale: float = 0.25, depth_scale: float = 0.5,
                         distortion_scale: float = 1.0,
                         placements: tuple[StaticCameraPlacement, ...] = DEFAULT_STATIC_PLACEMENTS
                         ) -> RigCalibration:
    """The synthetic rig's calibration (all eight devices), deterministic in `seed`.

    `color_scale`, `depth_scale`: image scale relative to the real sensors
    (1/4: 640 x 360 static and 480 x 270 head-mounted colour; 1/2: 320 x 288
    depth/IR); `distortion_scale` multiplies every distortion coefficient (0:
    ideal pinhole cameras). The head-mounted device has no `world_to_color`
    (its pose is per frame, `egopressure.synth.motion.head_trajectory`)."""
    if len(placements) != len(STATIC_TOKENS):
        raise ValueError(f"placements: need {len(STATIC_TOKENS)} static cameras, got {len(placements)}")
    rng = np.random.default_rng([int(seed), 0x816])
    cams = {}
    for i, token in enumerate(CAMERA_TOKENS):
        W, H = REAL_EGO_COLOR_SIZE if token == EGO_TOKEN else REAL_STATIC_COLOR_SIZE
        f = (W / 2) / np.tan(np.deg2rad(REAL_COLOR_HFOV_DEG / 2))
        color = _intrinsics(W, H, f, rng, distortion_scale, (-0.07, -0.03)).scaled(color_scale)
        Wd, Hd = REAL_DEPTH_SIZE
        depth = _intrinsics(Wd, Hd, REAL_DEPTH_FOCAL_PX, rng, distortion_scale, (-0.10, -0.05)).scaled(depth_scale)
        d2c = _depth_to_color(rng)
        w2c = None
        if token != EGO_TOKEN:
            p = placements[i - 1]
            jitter = StaticCameraPlacement(p.azimuth_deg + rng.uniform(-4, 4), p.elevation_deg + rng.uniform(-3, 3),
                                           float(np.clip(p.distance_m + rng.uniform(-0.02, 0.02), 0.4, 0.65)))
            target = WORKSPACE_CENTRE + rng.uniform(-0.01, 0.01, 3)
            w2c = rt_to_matrix(*static_camera_pose(jitter, target))
        cams[token] = CameraCalibration(token, color, depth, d2c, w2c, serial=f"SYN{int(seed) % 10000:04d}{i:02d}")
    return RigCalibration(cams)


def world_to_depth_rt(cam: CameraCalibration, world_to_color: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """World -> depth sensor (R (3, 3), T (3,) metres) of a device."""
    M = cam.world_to_depth(world_to_color)
    return M[:3, :3], M[:3, 3]


__all__ = [
    "DEFAULT_STATIC_PLACEMENTS", "REAL_COLOR_HFOV_DEG", "REAL_DEPTH_FOCAL_PX", "REAL_DEPTH_SIZE",
    "REAL_EGO_COLOR_SIZE", "REAL_STATIC_COLOR_SIZE", "SensorModel", "StaticCameraPlacement", "WORKSPACE_CENTRE",
    "make_rig_calibration", "opencv_distort", "project_camera_points", "static_camera_pose", "upright_look_at",
    "world_to_depth_rt",
]
