"""A small synthetic IR rig for the sync and tracking tests (and the tracking
benchmark): the default marker layout seen by known cameras, rendered as
saturated, pixel-integrated Gaussian spots into uint16 IR images with
background, noise, occluded markers and spurious blobs.

Independent of the library's own code paths except for `project_points`
(OpenCV's projection with distortion) and `look_at`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import erf

from egopressure.rig.camera import CameraCalibration, Intrinsics, look_at, matrix_to_rt, project_points, rt_to_matrix
from egopressure.rig.markers import MarkerLayout, default_marker_layout

EGO_IR = Intrinsics(252.1, 252.4, 159.4, 143.7, 320, 288, np.array([0.045, -0.02, 0.0004, -0.0003, 0.004, 0, 0, 0]))
"""The ego IR sensor: Azure Kinect NFOV depth at half resolution, mild radial distortion."""
EGO_COLOR = Intrinsics(480.0, 480.0, 319.5, 179.5, 640, 360)
SATURATION = 65535


def small_rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation (3, 3) from small angles in degrees about x, y, z."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()


def ego_calibration() -> CameraCalibration:
    """The head-mounted device: IR = depth sensor, colour camera 32 mm aside and slightly tilted."""
    d2c = rt_to_matrix(small_rotation(-5.8, 0.3, 0.1), np.array([-0.0321, -0.0021, 0.0039]))
    return CameraCalibration("d", EGO_COLOR, EGO_IR, d2c, None, "SYN-EGO")


def view_pose(azimuth_deg: float, elevation_deg: float, distance_m: float, roll_deg: float = 0.0,
              target: np.ndarray = np.zeros(3)) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera (R, T) of a camera on the upper hemisphere (z < 0) around
    `target`, looking at it, rolled about its optical axis."""
    az, el, roll = np.radians([azimuth_deg, elevation_deg, roll_deg])
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    eye = np.asarray(target, dtype=np.float64) + distance_m * d
    up = np.array([0.0, 0.0, -1.0]) if elevation_deg < 89.0 else np.array([np.cos(az), np.sin(az), 0.0])
    R, T = look_at(eye, target, up)
    c, s = np.cos(roll), np.sin(roll)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Rz @ R, Rz @ T


def render_spots(shape: tuple[int, int], centres: np.ndarray, flux: np.ndarray, sigma_px: float,
                 image: np.ndarray) -> None:
    """Add pixel-integrated Gaussian spots (total `flux` each) at sub-pixel
    `centres` (K, 2) (u, v) to the float image (H, W), in place."""
    H, W = shape
    r = int(np.ceil(5 * sigma_px)) + 1
    s2 = np.sqrt(2.0) * sigma_px
    for (u, v), f in zip(centres, flux):
        if not (-r < u < W + r and -r < v < H + r):
            continue
        u0, v0 = int(np.floor(u)) - r, int(np.floor(v)) - r
        xs = np.arange(u0, u0 + 2 * r + 2)
        ys = np.arange(v0, v0 + 2 * r + 2)
        gx = 0.5 * (erf((xs + 0.5 - u) / s2) - erf((xs - 0.5 - u) / s2))
        gy = 0.5 * (erf((ys + 0.5 - v) / s2) - erf((ys - 0.5 - v) / s2))
        x_ok = (xs >= 0) & (xs < W)
        y_ok = (ys >= 0) & (ys < H)
        if not x_ok.any() or not y_ok.any():
            continue
        image[np.ix_(ys[y_ok], xs[x_ok])] += f * np.outer(gy[y_ok], gx[x_ok])


@lru_cache(maxsize=8)
def _background_cached(H: int, W: int, level: float, gradient: float) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    img = level + gradient * (xx / W - 0.5) + 0.5 * gradient * (yy / H - 0.5)
    img.setflags(write=False)
    return img


def _background(H: int, W: int, level: float, gradient: float) -> np.ndarray:
    return _background_cached(H, W, float(level), float(gradient))


@dataclass
class IRScene:
    """How the IR image looks around the markers."""

    background: float = 900.0
    """Mean background level."""
    gradient: float = 300.0
    """Background ramp across the image (IR illumination fall-off)."""
    noise: float = 25.0
    """Gaussian read noise, intensity units."""
    flux: float = 1.2e6
    """Total intensity of a marker spot (its core saturates: peak ~ 0.15 x flux)."""
    sigma_px: float = 1.0
    """Gaussian width of a spot, pixels."""
    jitter_px: float = 0.1
    """Standard deviation of each spot's offset from the marker's projection,
    pixels, per frame and axis: LED beam asymmetry, calibration residue."""


def render_ir(intr: Intrinsics, R: np.ndarray, T: np.ndarray, layout: MarkerLayout, rng: np.random.Generator,
              lit: bool = True, hidden: np.ndarray | None = None, n_spurious: int = 0,
              scene: IRScene = IRScene()) -> tuple[np.ndarray, np.ndarray]:
    """One uint16 IR frame (H, W) of the markers seen by a camera (world -> camera
    R, T, intrinsics with distortion). `hidden`: (N,) bool markers not drawn
    (occluded). Spurious spots are drawn away from the markers.
    Returns (image, projected marker pixels (N, 2))."""
    H, W = intr.height, intr.width
    img = _background(H, W, scene.background, scene.gradient) + scene.noise * rng.standard_normal((H, W), np.float32)
    uv = project_points(layout.positions, R, T, intr)
    in_front = (layout.positions @ np.asarray(R).T + T)[:, 2] > 0
    if lit:
        show = in_front.copy()
        if hidden is not None:
            show &= ~np.asarray(hidden, dtype=bool)
        flux = scene.flux * rng.uniform(0.7, 1.3, len(uv))
        spots = uv + rng.normal(0.0, scene.jitter_px, uv.shape)
        render_spots((H, W), spots[show], flux[show], scene.sigma_px, img)
    if n_spurious:
        sp = []
        while len(sp) < n_spurious:
            p = rng.uniform([8, 8], [W - 8, H - 8])
            if np.min(np.linalg.norm(uv - p, axis=1)) > 12 and all(np.linalg.norm(p - q) > 12 for q in sp):
                sp.append(p)
        render_spots((H, W), np.array(sp), scene.flux * rng.uniform(0.3, 1.0, n_spurious), scene.sigma_px, img)
    return np.clip(img, 0, SATURATION).round().astype(np.uint16), uv


def ego_path(n_frames: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """Smooth head motion: world -> IR camera poses (R, T) of `n_frames`
    frames at 30 Hz, from the participant's side of the pad (elevation
    ~45-75 deg, distance ~0.4-0.6 m), looking around the pad centre."""
    t = np.arange(n_frames) / 30.0
    ph = rng.uniform(0, 2 * np.pi, 6)
    az = -90 + 25 * np.sin(0.35 * t + ph[0])
    el = 60 + 12 * np.sin(0.5 * t + ph[1])
    dist = 0.5 + 0.08 * np.sin(0.4 * t + ph[2])
    roll = 8 * np.sin(0.6 * t + ph[3])
    tx = 0.03 * np.sin(0.7 * t + ph[4])
    ty = 0.02 * np.sin(0.45 * t + ph[5])
    return [view_pose(az[i], el[i], dist[i], roll[i], np.array([tx[i], ty[i], 0.0])) for i in range(n_frames)]


def to_color(calib: CameraCalibration, R_d: np.ndarray, T_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World -> colour camera from world -> depth sensor."""
    return matrix_to_rt(calib.depth_to_color @ rt_to_matrix(R_d, T_d))


@dataclass
class EgoSequence:
    """Synthetic head-camera IR frames with their true poses."""

    ir: np.ndarray  # (F, H, W) uint16
    R: np.ndarray  # (F, 3, 3) world -> colour, true
    T: np.ndarray  # (F, 3)
    R_depth: np.ndarray  # (F, 3, 3) world -> IR sensor, true
    T_depth: np.ndarray
    hidden: np.ndarray  # (F, N) bool
    blanked: np.ndarray  # (F,) bool, frames with every marker hidden


def ego_sequence(n_frames: int, seed: int = 0, layout: MarkerLayout | None = None, p_hidden: float = 0.08,
                 p_spurious: float = 0.2, p_blank: float = 0.03, scene: IRScene = IRScene()) -> EgoSequence:
    """`n_frames` IR frames of the head camera on a smooth path: each marker
    hidden with probability `p_hidden` (the hand), a spurious blob with
    `p_spurious`, now and then a frame with every marker hidden (`p_blank`)."""
    layout = layout or default_marker_layout()
    rng = np.random.default_rng(seed)
    calib = ego_calibration()
    poses = ego_path(n_frames, rng)
    F, N = n_frames, len(layout)
    ir = np.zeros((F, EGO_IR.height, EGO_IR.width), np.uint16)
    R = np.zeros((F, 3, 3))
    T = np.zeros((F, 3))
    hidden = rng.random((F, N)) < p_hidden
    blanked = rng.random(F) < p_blank
    hidden[blanked] = True
    for i, (Rd, Td) in enumerate(poses):
        n_sp = int(rng.random() < p_spurious)
        ir[i], _ = render_ir(EGO_IR, Rd, Td, layout, rng, True, hidden[i], n_sp, scene)
        R[i], T[i] = to_color(calib, Rd, Td)
    return EgoSequence(ir, R, T, np.array([p[0] for p in poses]), np.array([p[1] for p in poses]), hidden, blanked)


def rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (degrees) of Ra Rb^T for (..., 3, 3) rotations."""
    M = np.einsum("...ij,...kj->...ik", Ra, Rb)
    c = np.clip((np.trace(M, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(c))
