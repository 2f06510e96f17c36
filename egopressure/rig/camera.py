"""Rig cameras: OpenCV pinhole intrinsics with distortion, extrinsics, and the
release's calibration JSON form.

Conventions (FORMATS.md):

- Pixel coordinates are OpenCV's: (u, v) = (column, row), the centre of pixel
  (0, 0) at (0.0, 0.0).
- World -> camera extrinsics are (R (3, 3), T (3,)) in metres:
  P_cam = R @ P_world + T. The release stores static cameras as a 4 x 4
  `ModelViewMatrix` in millimetres (world points scaled by 1000 before applying).
- `DepthToColor` maps the depth sensor frame to the colour frame of the same
  device, 4 x 4 with the translation in millimetres (as the k4a SDK's
  extrinsics).
- Distortion: OpenCV's rational model, coefficients (k1, k2, p1, p2, k3, k4,
  k5, k6); the release names them k1..k6, p1, p2.

Camera tokens: "d" is the head-mounted camera, "1".."7" the static ones. In a
sequence config they are keyed "0" (= d) and "1".."7".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

CAMERA_TOKENS: tuple[str, ...] = ("d", "1", "2", "3", "4", "5", "6", "7")
"""All camera tokens, head-mounted first."""
STATIC_TOKENS: tuple[str, ...] = CAMERA_TOKENS[1:]
"""The seven static cameras."""
EGO_TOKEN = "d"
"""The head-mounted (egocentric) camera."""


def token_to_key(token: str) -> str:
    """Camera token ("d", "1".."7") -> release calibration key ("0".."7")."""
    if token not in CAMERA_TOKENS:
        raise ValueError(f"unknown camera token {token!r}; expected one of {CAMERA_TOKENS}")
    return "0" if token == EGO_TOKEN else token


def key_to_token(key: str) -> str:
    """Release calibration key ("0".."7") -> camera token ("d", "1".."7")."""
    if key == "0":
        return EGO_TOKEN
    if key in STATIC_TOKENS:
        return key
    raise ValueError(f"unknown camera calibration key {key!r}; expected '0'..'7'")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics with OpenCV distortion, in pixels.

    `dist` is (8,) in OpenCV order (k1, k2, p1, p2, k3, k4, k5, k6).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(8))

    def __post_init__(self) -> None:
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if dist.shape != (8,):
            raise ValueError(f"distortion must have 8 coefficients (k1,k2,p1,p2,k3..k6), got {dist.shape}")
        object.__setattr__(self, "dist", dist)

    @property
    def K(self) -> np.ndarray:
        """Camera matrix, (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """Image size as (height, width)."""
        return self.height, self.width

    def scaled(self, s: float) -> "Intrinsics":
        """The same camera at an image scaled by `s` (pixel-centre convention kept)."""
        return Intrinsics(
            fx=self.fx * s,
            fy=self.fy * s,
            cx=(self.cx + 0.5) * s - 0.5,
            cy=(self.cy + 0.5) * s - 0.5,
            width=int(round(self.width * s)),
            height=int(round(self.height * s)),
            dist=self.dist.copy(),
        )

    def without_distortion(self) -> "Intrinsics":
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height, np.zeros(8))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Intrinsics):
            return NotImplemented
        return (
            (self.fx, self.fy, self.cx, self.cy, self.width, self.height)
            == (other.fx, other.fy, other.cx, other.cy, other.width, other.height)
            and np.array_equal(self.dist, other.dist)
        )

    def __hash__(self) -> int:
        return hash((self.fx, self.fy, self.cx, self.cy, self.width, self.height, self.dist.tobytes()))


def rt_to_matrix(R: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) homogeneous transform."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(T).reshape(3)
    return M


def matrix_to_rt(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) homogeneous transform -> ((3, 3), (3,))."""
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(f"expected a 4 x 4 transform, got {M.shape}")
    return M[:3, :3].copy(), M[:3, 3].copy()


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, -1.0])) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera (R, T) of an OpenCV camera (x right, y down, z forward)
    at `eye` (3,) looking at `target` (3,), metres. `up` is the world direction
    that should appear upwards in the image (default -z: away from the pad)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: `up` is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def transform_points(R: np.ndarray, T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply P' = R P + T to points (..., 3)."""
    return np.asarray(points) @ np.asarray(R).T + np.asarray(T).reshape(3)


def project_points(points_world: np.ndarray, R: np.ndarray, T: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Project world points (N, 3) metres into pixels (N, 2) with distortion."""
    pts = np.ascontiguousarray(np.asarray(points_world, dtype=np.float64).reshape(-1, 3))  # OpenCV needs C order
    if len(pts) == 0:
        return np.zeros((0, 2))
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(R, dtype=np.float64))
    uv, _ = cv2.projectPoints(pts, rvec, np.asarray(T, dtype=np.float64).reshape(3, 1), intr.K, intr.dist)
    return uv.reshape(-1, 2)


def undistort_pixels(uv: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Distorted pixels (N, 2) -> ideal (undistorted) pixels of the same K, (N, 2)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
    if len(uv) == 0:
        return np.zeros((0, 2))
    out = cv2.undistortPoints(uv, intr.K, intr.dist, P=intr.K,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10))
    return out.reshape(-1, 2)


def model_view_matrix(token: str, block: dict) -> np.ndarray | None:
    """World -> colour (4, 4), metres, from a release calibration block's 'ModelViewMatrix'
    (translation in millimetres); None for the ego camera without one (it is tracked per
    frame). Raises ValueError naming the camera when the matrix is not 4 x 4 or a static
    camera lacks it."""
    if "ModelViewMatrix" not in block:
        if token != EGO_TOKEN:
            raise ValueError(f"static camera {token!r}: calibration field 'ModelViewMatrix' is missing")
        return None
    w2c = np.array(block["ModelViewMatrix"], dtype=np.float64)
    if w2c.shape != (4, 4):
        raise ValueError(f"camera {token!r}: ModelViewMatrix must be 4 x 4, got {w2c.shape}")
    w2c[:3, 3] /= 1000.0
    return w2c


@dataclass(frozen=True)
class CameraCalibration:
    """One RGB-D device of the rig.

    - `color`, `depth`: intrinsics of the colour camera and of the depth/IR
      sensor (the IR images come from the depth sensor).
    - `depth_to_color`: (4, 4), depth sensor -> colour camera, metres.
    - `world_to_color`: (4, 4), world -> colour camera, metres; None for the
      head-mounted camera, whose pose is tracked per frame.
    """

    token: str
    color: Intrinsics
    depth: Intrinsics
    depth_to_color: np.ndarray
    world_to_color: np.ndarray | None
    serial: str = ""

    @property
    def is_static(self) -> bool:
        return self.world_to_color is not None

    @property
    def R(self) -> np.ndarray:
        """World -> colour rotation (3, 3) of a static camera."""
        return self._w2c()[:3, :3]

    @property
    def T(self) -> np.ndarray:
        """World -> colour translation (3,) of a static camera, metres."""
        return self._w2c()[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """Colour camera centre in the world, (3,) metres."""
        return -self.R.T @ self.T

    def _w2c(self) -> np.ndarray:
        if self.world_to_color is None:
            raise ValueError(f"camera {self.token!r} is head-mounted: its pose is per frame (ego_R, ego_T)")
        return self.world_to_color

    def world_to_depth(self, world_to_color: np.ndarray | None = None) -> np.ndarray:
        """World -> depth sensor (4, 4), metres, from a world -> colour pose
        (the static calibration if omitted)."""
        w2c = self._w2c() if world_to_color is None else world_to_color
        return np.linalg.inv(self.depth_to_color) @ w2c

    # -- release JSON ------------------------------------------------------

    def to_release_json(self) -> dict:
        """The release's per-camera calibration block (colour intrinsics,
        DepthToColor and ModelViewMatrix in millimetres)."""
        c = self.color
        k1, k2, p1, p2, k3, k4, k5, k6 = (float(v) for v in c.dist)
        d2c = np.array(self.depth_to_color, dtype=np.float64).copy()
        d2c[:3, 3] *= 1000.0
        out = {
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            "k1": k1, "k2": k2, "k3": k3, "k4": k4, "k5": k5, "k6": k6, "p1": p1, "p2": p2,
            "DepthToColor": d2c.tolist(),
            "ImageSizeX": c.width, "ImageSizeY": c.height,
            "SerialNo": self.serial,
        }
        if self.world_to_color is not None:
            mv = np.array(self.world_to_color, dtype=np.float64).copy()
            mv[:3, 3] *= 1000.0
            out["ModelViewMatrix"] = mv.tolist()
        return out

    def to_k4a_json(self) -> dict:
        """An Azure-Kinect-style calibration blob for the device: both sensors'
        intrinsics (normalised by the image size, as the k4a raw calibration
        stores them) and the depth -> colour extrinsics (metres)."""

        def cam(intr: Intrinsics, location: str, purpose: str, rt: np.ndarray) -> dict:
            k1, k2, p1, p2, k3, k4, k5, k6 = (float(v) for v in intr.dist)
            return {
                "Intrinsics": {
                    "ModelType": "CALIBRATION_LensDistortionModelBrownConrady",
                    "ModelParameterCount": 14,
                    "ModelParameters": [
                        (intr.cx + 0.5) / intr.width, (intr.cy + 0.5) / intr.height,
                        intr.fx / intr.width, intr.fy / intr.height,
                        k1, k2, k3, k4, k5, k6, 0.0, 0.0, p2, p1,
                    ],
                },
                "Location": location,
                "Purpose": purpose,
                "Rt": {"Rotation": rt[:3, :3].reshape(-1).tolist(), "Translation": rt[:3, 3].tolist()},
                "SensorHeight": intr.height,
                "SensorWidth": intr.width,
            }

        # k4a stores each camera's extrinsics relative to the depth sensor.
        return {
            "CalibrationInformation": {
                "Cameras": [
                    cam(self.depth, "CALIBRATION_CameraLocationD0", "CALIBRATION_CameraPurposeDepth", np.eye(4)),
                    cam(self.color, "CALIBRATION_CameraLocationPV0", "CALIBRATION_CameraPurposePhotoVideo",
                        np.asarray(self.depth_to_color)),
                ],
                "SerialNo": self.serial,
            }
        }

    @staticmethod
    def from_release_json(token: str, block: dict, k4a: dict | None = None) -> "CameraCalibration":
        """Inverse of `to_release_json` (+ `to_k4a_json` for the depth sensor).

        Without a k4a blob the depth sensor is assumed to share the colour
        intrinsics (a release slice without `_k4a/` files)."""
        try:
            color = Intrinsics(
                fx=float(block["fx"]), fy=float(block["fy"]), cx=float(block["cx"]), cy=float(block["cy"]),
                width=int(block["ImageSizeX"]), height=int(block["ImageSizeY"]),
                dist=np.array([block[k] for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")], dtype=np.float64),
            )
            d2c = np.array(block["DepthToColor"], dtype=np.float64)
        except KeyError as exc:
            raise ValueError(f"camera {token!r}: calibration field {exc.args[0]!r} is missing") from None
        if d2c.shape != (4, 4):
            raise ValueError(f"camera {token!r}: DepthToColor must be 4 x 4, got {d2c.shape}")
        d2c[:3, 3] /= 1000.0
        w2c = model_view_matrix(token, block)
        depth = color
        if k4a is not None:
            depth = _k4a_depth_intrinsics(token, k4a)
        return CameraCalibration(token, color, depth, d2c, w2c, str(block.get("SerialNo", "")))


def _k4a_depth_intrinsics(token: str, k4a: dict) -> Intrinsics:
    try:
        cams = k4a["CalibrationInformation"]["Cameras"]
        cam = next(c for c in cams if c["Purpose"] == "CALIBRATION_CameraPurposeDepth")
        p = cam["Intrinsics"]["ModelParameters"]
        w, h = int(cam["SensorWidth"]), int(cam["SensorHeight"])
    except (KeyError, StopIteration) as exc:
        raise ValueError(f"camera {token!r}: k4a calibration has no depth camera block ({exc})") from None
    cx, cy, fx, fy, k1, k2, k3, k4, k5, k6, _, _, p2, p1 = (float(v) for v in p[:14])
    return Intrinsics(fx * w, fy * h, cx * w - 0.5, cy * h - 0.5, w, h, np.array([k1, k2, p1, p2, k3, k4, k5, k6]))


@dataclass(frozen=True)
class RigCalibration:
    """All eight devices of the rig, keyed by token."""

    cameras: dict[str, CameraCalibration]

    def __post_init__(self) -> None:
        missing = [t for t in CAMERA_TOKENS if t not in self.cameras]
        if missing:
            raise ValueError(f"rig calibration is missing camera(s) {missing}")

    def __getitem__(self, token: str) -> CameraCalibration:
        return self.cameras[token]

    @property
    def static(self) -> list[CameraCalibration]:
        return [self.cameras[t] for t in STATIC_TOKENS]

    def to_release_json(self) -> dict:
        """`camera_calibrations` keyed "0".."7"."""
        return {token_to_key(t): self.cameras[t].to_release_json() for t in CAMERA_TOKENS}

    @staticmethod
    def from_release_json(calibrations: dict, k4a: dict[str, dict] | None = None) -> "RigCalibration":
        """From `camera_calibrations` (keyed "0".."7") and optional k4a blobs keyed by token."""
        cams = {}
        for key in ("0", *STATIC_TOKENS):
            if key not in calibrations:
                raise ValueError(f"camera_calibrations: camera {key!r} is missing")
            token = key_to_token(key)
            cams[token] = CameraCalibration.from_release_json(token, calibrations[key], (k4a or {}).get(token))
        return RigCalibration(cams)
