"""Calibration error of the simulated rig: the rig files the session writes
are a realistic, slightly wrong calibration of the cameras the images were
rendered with.

A real multi-camera calibration reprojects points of the workspace a few
tenths of a pixel away from where the true cameras see them, and the IR
markers' positions on the pad frame are registered to the pad to about a
millimetre. The simulator renders every image, depth map, IR frame and mask
with the *rendering* rig (`egopressure.synth.rig.make_rig_calibration`) and
writes into `rig/` a *written* rig drawn from it here:

- every colour camera (the seven static ones and the head-mounted one): focal
  length scaled by 1 + e (e ~ N(0, `intrinsics_focal_rel`^2), fx and fy
  alike: a calibration gets the aspect right), principal point moved by
  N(0, `principal_point_px`^2) per axis (pixels of the real sensor, scaled
  with the image like the intrinsics);
- every static camera's pose (`world_to_color`): rotated about its own centre
  by an axis-angle vector with components N(0, `rotation_deg`^2), and its
  centre moved by N(0, `translation_mm`^2) per world axis; the head-mounted
  camera has no static pose (it is tracked per frame);
- the IR markers (`markers.json`, the marker frame the sync and head tracking
  read): the whole frame moved against the pad by N(0,
  `pad_registration_mm`^2) per axis and turned about the pad normal by
  N(0, `pad_rotation_deg`^2), plus N(0, `marker_position_mm`^2) per marker
  and axis.

The depth sensors' intrinsics and `DepthToColor` stay the factory values
(exact); a moved colour pose moves its device's depth sensor with it.

The ground truth keeps the rendering rig: `write_rendering_rig` stores it
beside the session (`<session>.groundtruth/rendering_rig.json`, exact float64
values) and `load_rendering_rig` reads it back, for whatever evaluates the
platform against the truth or simulates what a person sees in the images
(clicks on the images project with the rendering cameras).

`calibration_reprojection_rms_px` measures the error the way it matters: the
RMS distance, in pixels of the written images, between where the rendering
and the written camera project points of the hand's workspace
(`workspace_points`). With the defaults it is ~0.4 px at the default colour
resolution (640 x 360 static, 480 x 270 head-mounted) and the marker error
(`marker_registration_rms_mm`) ~1 mm. Draws are seeded by the session seed
alone (`calibration_error_rng`), independent of every other draw, so the
error changes nothing but the rig files.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pydantic import Field

from egopressure.configbase import ConfigBase
from egopressure.rig.camera import (
    CAMERA_TOKENS, EGO_TOKEN, STATIC_TOKENS, CameraCalibration, Intrinsics, RigCalibration, project_points,
    rt_to_matrix,
)
from egopressure.rig.markers import MarkerLayout
from egopressure.rig.pad import PAD_HEIGHT_M, PAD_WIDTH_M
from egopressure.synth.rig import REAL_EGO_COLOR_SIZE, REAL_STATIC_COLOR_SIZE, WORKSPACE_CENTRE, upright_look_at

RENDERING_RIG_FILE = "rendering_rig.json"
"""Name of the rendering rig's file in `<session>.groundtruth/`."""
RENDERING_RIG_FORMAT = "egopressure-synth-rendering-rig/1"
"""`format` field of `rendering_rig.json`."""
HAND_VOLUME_HEIGHT_M = 0.12
"""Height of the hand's workspace above the pad (the volume `workspace_points` spans), metres."""


class CalibrationErrorConfig(ConfigBase):
    """How far the written rig calibration is from the rendering cameras (see
    the module docstring). All-zero: the rig files are the rendering cameras."""

    intrinsics_focal_rel: float = Field(0.0015, ge=0, le=0.05)
    """Standard deviation of the relative focal length error of every colour
    camera (fx and fy scaled by the same 1 + e), unitless (0.0015 = 0.15 %)."""
    principal_point_px: float = Field(0.6, ge=0, le=50)
    """Standard deviation, per axis, of the principal point error of every
    colour camera, pixels of the real sensor (2560 x 1440 static, 1920 x 1080
    head-mounted); scaled with the simulated image (0.15 px at color_scale 0.25)."""
    rotation_deg: float = Field(0.025, ge=0, le=5)
    """Standard deviation, per axis, of the rotation error of every static
    camera's pose (an axis-angle vector about the camera centre), degrees."""
    translation_mm: float = Field(0.25, ge=0, le=50)
    """Standard deviation, per world axis, of the error of every static camera's centre, millimetres."""
    pad_registration_mm: float = Field(0.5, ge=0, le=50)
    """Standard deviation, per axis, of the translation of the whole IR marker
    frame against the pad (the world frame) in the written `markers.json`, millimetres."""
    pad_rotation_deg: float = Field(0.15, ge=0, le=10)
    """Standard deviation of the marker frame's rotation about the pad normal
    (through the pad centre) in the written `markers.json`, degrees."""
    marker_position_mm: float = Field(0.2, ge=0, le=20)
    """Standard deviation, per axis, of each marker's own position error in
    the written `markers.json`, millimetres."""

    @property
    def is_zero(self) -> bool:
        """True when every error is 0 (the written rig is the rendering rig)."""
        return all(v == 0 for v in self.model_dump().values())


def calibration_error_rng(seed: int) -> np.random.Generator:
    """The Generator of the calibration error of the session with `seed`
    (its own stream: drawing it changes no other draw)."""
    return np.random.default_rng([int(seed), 0xCA1E])


# -- drawing the written rig ----------------------------------------------------------------


def _real_color_width(token: str) -> int:
    return (REAL_EGO_COLOR_SIZE if token == EGO_TOKEN else REAL_STATIC_COLOR_SIZE)[0]


def perturb_intrinsics(intr: Intrinsics, cfg: CalibrationErrorConfig, rng: np.random.Generator,
                       real_width: int) -> Intrinsics:
    """`intr` with a focal and principal point error drawn from `cfg`;
    `real_width`: the real sensor's width, pixels (sets the pixel scale of
    `principal_point_px`). Distortion and image size are kept."""
    e = rng.normal(0.0, 1.0, 3)
    s = 1.0 + cfg.intrinsics_focal_rel * e[0]
    pp = cfg.principal_point_px * intr.width / float(real_width) * e[1:]
    if cfg.intrinsics_focal_rel == 0 and cfg.principal_point_px == 0:
        return intr
    return Intrinsics(intr.fx * s, intr.fy * s, intr.cx + pp[0], intr.cy + pp[1], intr.width, intr.height,
                      intr.dist.copy())


def perturb_pose(world_to_color: np.ndarray, cfg: CalibrationErrorConfig, rng: np.random.Generator) -> np.ndarray:
    """A static camera's (4, 4) world -> colour pose (metres) with the
    rotation (about the camera centre) and centre errors of `cfg`."""
    e = rng.normal(0.0, 1.0, 6)
    if cfg.rotation_deg == 0 and cfg.translation_mm == 0:
        return np.array(world_to_color, dtype=np.float64)
    R, T = world_to_color[:3, :3], world_to_color[:3, 3]
    dR, _ = cv2.Rodrigues(np.deg2rad(cfg.rotation_deg) * e[:3])
    C = -R.T @ T + cfg.translation_mm / 1000.0 * e[3:]
    R2 = dR @ R
    out = np.eye(4)
    out[:3, :3] = R2
    out[:3, 3] = -R2 @ C
    return out


def perturb_marker_layout(layout: MarkerLayout, cfg: CalibrationErrorConfig, rng: np.random.Generator
                          ) -> MarkerLayout:
    """The marker layout as a pad registration with the errors of `cfg` writes it."""
    e = rng.normal(0.0, 1.0, 4)
    per_marker = rng.normal(0.0, 1.0, layout.positions.shape)
    if cfg.pad_registration_mm == 0 and cfg.pad_rotation_deg == 0 and cfg.marker_position_mm == 0:
        return layout
    a = np.deg2rad(cfg.pad_rotation_deg) * e[0]
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    pos = (layout.positions @ Rz.T + cfg.pad_registration_mm / 1000.0 * e[1:]
           + cfg.marker_position_mm / 1000.0 * per_marker)
    return MarkerLayout(layout.ids, pos)


def written_rig(rendering: RigCalibration, markers: MarkerLayout, cfg: CalibrationErrorConfig, seed: int
                ) -> tuple[RigCalibration, MarkerLayout]:
    """The calibration and marker layout the session writes for the rendering
    rig and markers: drawn from `cfg`, deterministic in `seed`. A zero `cfg`
    returns the rendering objects themselves."""
    if cfg.is_zero:
        return rendering, markers
    rng = calibration_error_rng(seed)
    cams = {}
    for t in CAMERA_TOKENS:  # fixed order and a fixed number of draws per camera: reproducible per token
        cam = rendering[t]
        color = perturb_intrinsics(cam.color, cfg, rng, _real_color_width(t))
        pose = perturb_pose(cam.world_to_color if cam.is_static else np.eye(4), cfg, rng)
        cams[t] = CameraCalibration(t, color, cam.depth, np.array(cam.depth_to_color, dtype=np.float64),
                                    pose if cam.is_static else None, cam.serial)
    return RigCalibration(cams), perturb_marker_layout(markers, cfg, rng)


# -- measuring it -----------------------------------------------------------------------------


def workspace_points(n_xy: int = 9, n_z: int = 5, height_m: float = HAND_VOLUME_HEIGHT_M) -> np.ndarray:
    """(n_xy * n_xy * n_z, 3) world points, metres: a regular grid over the
    pad's sensing rectangle from the pad surface (z = 0) to `height_m` above
    it (z = -height_m): the volume the hand moves in."""
    if n_xy < 2 or n_z < 2:
        raise ValueError(f"workspace_points: need n_xy >= 2 and n_z >= 2, got {n_xy}, {n_z}")
    x = np.linspace(-PAD_WIDTH_M / 2, PAD_WIDTH_M / 2, n_xy)
    y = np.linspace(-PAD_HEIGHT_M / 2, PAD_HEIGHT_M / 2, n_xy)
    z = np.linspace(0.0, -float(height_m), n_z)
    return np.stack(np.meshgrid(x, y, z, indexing="ij"), axis=-1).reshape(-1, 3)


def nominal_head_pose() -> np.ndarray:
    """(4, 4) world -> colour pose of the head-mounted camera at the
    participants' mean head position, looking at the workspace centre (the
    pose at which its intrinsics error is measured)."""
    return rt_to_matrix(*upright_look_at(np.array([0.0, 0.30, -0.40]), WORKSPACE_CENTRE))


def reprojection_errors_px(rendering: RigCalibration, written: RigCalibration, points: np.ndarray,
                           tokens: tuple[str, ...] = STATIC_TOKENS,
                           poses: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Per camera token: (n,) pixel distances between the projections of the
    world points `points` (N, 3) metres by the rendering and by the written
    camera (colour intrinsics with distortion), over the n points in front of
    the rendering camera that it sees inside its image.

    `poses`: world -> colour (4, 4) metres for cameras without a static pose
    (the head-mounted one), used for both rigs (its pose comes from tracking,
    not from the calibration)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = {}
    for t in tokens:
        a, b = rendering[t], written[t]
        if a.color.width != b.color.width or a.color.height != b.color.height:
            raise ValueError(f"camera {t!r}: image sizes differ ({a.color.width} x {a.color.height} rendered, "
                             f"{b.color.width} x {b.color.height} written)")
        if a.is_static:
            Ma, Mb = a.world_to_color, b.world_to_color
        elif poses is not None and t in poses:
            Ma = Mb = np.asarray(poses[t], dtype=np.float64)
        else:
            raise ValueError(f"camera {t!r} has no static pose: pass its world -> colour pose in `poses`")
        z = pts @ Ma[:3, :3].T[:, 2] + Ma[2, 3]
        ua = project_points(pts, Ma[:3, :3], Ma[:3, 3], a.color)
        ub = project_points(pts, Mb[:3, :3], Mb[:3, 3], b.color)
        W, H = a.color.width, a.color.height
        seen = (z > 0) & (ua[:, 0] >= -0.5) & (ua[:, 0] < W - 0.5) & (ua[:, 1] >= -0.5) & (ua[:, 1] < H - 0.5)
        out[t] = np.linalg.norm(ua[seen] - ub[seen], axis=1)
    return out


def calibration_reprojection_rms_px(rendering: RigCalibration, written: RigCalibration,
                                    points: np.ndarray | None = None, tokens: tuple[str, ...] = STATIC_TOKENS,
                                    poses: dict[str, np.ndarray] | None = None) -> float:
    """RMS reprojection error (pixels of the written images) of the written
    calibration against the rendering cameras, pooled over the cameras
    `tokens` and the points each sees (`reprojection_errors_px`); `points`
    default to `workspace_points()`. NaN if no camera sees a point."""
    errs = reprojection_errors_px(rendering, written, workspace_points() if points is None else points, tokens, poses)
    e = np.concatenate(list(errs.values())) if errs else np.zeros(0)
    return float(np.sqrt(np.mean(e * e))) if len(e) else float("nan")


def marker_registration_rms_mm(true: MarkerLayout, written: MarkerLayout) -> float:
    """RMS distance between the true and the written marker positions, millimetres."""
    if true.ids != written.ids:
        raise ValueError(f"marker layouts differ in their ids: {true.ids} vs {written.ids}")
    d = np.linalg.norm(true.positions - written.positions, axis=1)
    return float(1000.0 * np.sqrt(np.mean(d * d)))


# -- the rendering rig in the ground truth ------------------------------------------------------


def _intrinsics_json(i: Intrinsics) -> dict:
    return {"fx": float(i.fx), "fy": float(i.fy), "cx": float(i.cx), "cy": float(i.cy), "width": int(i.width),
            "height": int(i.height), "dist": [float(v) for v in i.dist]}


def _intrinsics_from(d: dict) -> Intrinsics:
    return Intrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]),
                      int(d["height"]), np.array(d["dist"], dtype=np.float64))


def _matrix_json(m: np.ndarray) -> list:
    return [[float(v) for v in row] for row in np.asarray(m, dtype=np.float64)]


def rendering_rig_json(rendering: RigCalibration, markers: MarkerLayout, written: RigCalibration,
                       written_markers: MarkerLayout, cfg: CalibrationErrorConfig) -> dict:
    """The `rendering_rig.json` object: the rendering cameras (colour and
    depth intrinsics, `depth_to_color` and `world_to_color` in metres, float64
    exactly as rendered), the rendering marker layout, the calibration error
    config, and the written rig's measured errors (`reprojection_rms_px`
    per camera over `workspace_points()`, the head-mounted one at
    `nominal_head_pose()`; `marker_rms_mm`)."""
    pts = workspace_points()
    per_cam = reprojection_errors_px(rendering, written, pts, CAMERA_TOKENS, {EGO_TOKEN: nominal_head_pose()})
    rms = {t: float(np.sqrt(np.mean(e * e))) if len(e) else None for t, e in per_cam.items()}
    cams = {}
    for t in CAMERA_TOKENS:
        c = rendering[t]
        cams[t] = {"color": _intrinsics_json(c.color), "depth": _intrinsics_json(c.depth),
                   "depth_to_color": _matrix_json(c.depth_to_color),
                   "world_to_color": _matrix_json(c.world_to_color) if c.is_static else None, "serial": c.serial}
    return {
        "format": RENDERING_RIG_FORMAT, "cameras": cams, "markers": markers.to_json(),
        "calibration_error": cfg.model_dump(mode="json"),
        "written_errors": {
            "reprojection_rms_px": rms,
            "static_reprojection_rms_px": calibration_reprojection_rms_px(rendering, written, pts),
            "marker_rms_mm": marker_registration_rms_mm(markers, written_markers),
        },
    }


def write_rendering_rig(groundtruth_dir: str | os.PathLike, rendering: RigCalibration, markers: MarkerLayout,
                        written: RigCalibration, written_markers: MarkerLayout, cfg: CalibrationErrorConfig) -> Path:
    """Write `rendering_rig.json` (`rendering_rig_json`) into the ground-truth folder; returns its path."""
    path = Path(groundtruth_dir) / RENDERING_RIG_FILE
    obj = rendering_rig_json(rendering, markers, written, written_markers, cfg)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


@dataclass(frozen=True)
class RenderingRig:
    """The cameras and markers a simulated session was rendered with (the truth).

    - `calibration`: the rendering cameras (the head-mounted one without a static pose);
    - `markers`: the true IR marker positions, world metres;
    - `written_errors`: the written rig's measured errors (see `rendering_rig_json`).
    """

    calibration: RigCalibration
    markers: MarkerLayout
    written_errors: dict


def load_rendering_rig(session_dir: str | os.PathLike) -> RenderingRig:
    """The rendering rig of a simulated session, from
    `<session>.groundtruth/rendering_rig.json`; errors name the file and field."""
    from egopressure.synth.groundtruth import groundtruth_dir

    path = groundtruth_dir(session_dir) / RENDERING_RIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no rendering rig (not a simulated session, or simulated before the "
                                f"calibration error existed)")
    d = json.loads(path.read_text(encoding="utf-8"))
    if d.get("format") != RENDERING_RIG_FORMAT:
        raise ValueError(f"{path}: field 'format' must be {RENDERING_RIG_FORMAT!r}, got {d.get('format')!r}")
    try:
        cams = {}
        for t in CAMERA_TOKENS:
            c = d["cameras"][t]
            w2c = c["world_to_color"]
            cams[t] = CameraCalibration(t, _intrinsics_from(c["color"]), _intrinsics_from(c["depth"]),
                                        np.array(c["depth_to_color"], dtype=np.float64),
                                        None if w2c is None else np.array(w2c, dtype=np.float64), str(c["serial"]))
        markers = MarkerLayout.from_json(d["markers"], path)
        return RenderingRig(RigCalibration(cams), markers, dict(d["written_errors"]))
    except KeyError as exc:
        raise ValueError(f"{path}: field {exc.args[0]!r} is missing") from None


__all__ = [
    "CalibrationErrorConfig", "HAND_VOLUME_HEIGHT_M", "RENDERING_RIG_FILE", "RENDERING_RIG_FORMAT", "RenderingRig",
    "calibration_error_rng", "calibration_reprojection_rms_px", "load_rendering_rig", "marker_registration_rms_mm",
    "nominal_head_pose", "perturb_intrinsics", "perturb_marker_layout", "perturb_pose", "reprojection_errors_px",
    "rendering_rig_json", "workspace_points", "write_rendering_rig", "written_rig",
]
