"""Azure Kinect factory calibration -> the rig's camera model, with the SDK's semantics.

An Azure Kinect stores one factory calibration (`calibration.json`, the
`K4A_CALIBRATION_FILE` attachment of a k4arecorder MKV) for the full sensors:
per camera `Intrinsics.ModelParameters` = (cx, cy, fx, fy, k1, k2, k3, k4, k5,
k6, codx, cody, p2, p1), principal point and focal length *normalised* by the
calibration image size and *0-cornered* ((0, 0) is the top-left corner of the
top-left pixel), `SensorWidth` x `SensorHeight` (depth 1024 x 1024, colour
4096 x 3072), and `Rt`, the camera's pose relative to the depth camera
(rotation row-major, translation in metres).

The SDK turns it into the camera of a recorded mode
(src/transformation/mode_specific_calibration.c): scale by the mode's binned
calibration resolution (Wb, Hb), subtract the mode's crop offset (ox, oy),
subtract 0.5 (OpenCV's 0-centred pixels); a colour calibration stored at 16:9
(legacy) is first made 4:3. `mode_camera`, `depth_mode_intrinsics` and
`color_mode_intrinsics` do exactly that (in float64; the SDK computes in
float32, which differs by < 1e-3 px), and map the k4a parameter order to
OpenCV's rational model (k1, k2, p1, p2, k3, k4, k5, k6). `depth_to_color`
composes the extrinsics as the SDK does (src/transformation/transformation.c:
source -> target = Rt_target * Rt_source^-1), in metres.

`factory_camera_json` is the inverse, for writers (the rig simulator): from a
mode camera back to a factory-style, normalised, 0-cornered block.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egopressure.rig.camera import Intrinsics, rt_to_matrix

DEPTH_SENSOR_SIZE = (1024, 1024)
"""(width, height) of the depth calibration the SDK requires, pixels."""
COLOR_SENSOR_SIZE = (4096, 3072)
"""(width, height) of a 4:3 colour factory calibration, pixels."""
PURPOSE_DEPTH = "CALIBRATION_CameraPurposeDepth"
PURPOSE_COLOR = "CALIBRATION_CameraPurposePhotoVideo"


class K4aCalibrationError(ValueError):
    """A factory calibration the SDK would refuse; the message names the field."""


@dataclass(frozen=True)
class ModeInfo:
    """One recorded mode (the SDK's `k4a_camera_calibration_mode_info_t`).

    - `binned`: (Wb, Hb), the calibration image scaled to the mode's binning, pixels;
    - `crop`: (ox, oy), the crop offset of the mode's image in it, pixels;
    - `output`: (W, H), the mode's image size, pixels.
    """

    binned: tuple[int, int]
    crop: tuple[int, int]
    output: tuple[int, int]


DEPTH_MODES: dict[str, ModeInfo] = {
    "NFOV_2X2BINNED": ModeInfo((512, 512), (96, 90), (320, 288)),
    "NFOV_UNBINNED": ModeInfo((1024, 1024), (192, 180), (640, 576)),
    "WFOV_2X2BINNED": ModeInfo((512, 512), (0, 0), (512, 512)),
    "WFOV_UNBINNED": ModeInfo((1024, 1024), (0, 0), (1024, 1024)),
    "PASSIVE_IR": ModeInfo((1024, 1024), (0, 0), (1024, 1024)),
}
"""`K4A_DEPTH_MODE` -> mode info (mode_specific_calibration.c)."""

COLOR_RESOLUTIONS: dict[str, ModeInfo] = {
    "720P": ModeInfo((1280, 960), (0, 120), (1280, 720)),
    "1080P": ModeInfo((1920, 1440), (0, 180), (1920, 1080)),
    "1440P": ModeInfo((2560, 1920), (0, 240), (2560, 1440)),
    "1536P": ModeInfo((2048, 1536), (0, 0), (2048, 1536)),
    "2160P": ModeInfo((3840, 2880), (0, 360), (3840, 2160)),
    "3072P": ModeInfo((4096, 3072), (0, 0), (4096, 3072)),
}
"""Colour resolution (the part of `K4A_COLOR_MODE` after the format) -> mode info."""

COLOR_FORMATS = ("MJPG", "NV12", "YUY2", "BGRA")
"""Colour formats of `K4A_COLOR_MODE` (`<format>_<resolution>`, e.g. MJPG_720P)."""

_LEGACY_16_9 = ModeInfo((4096, 2304), (0, -384), (4096, 3072))
"""The SDK's conversion of a 16:9 (legacy) colour calibration to 4:3."""


def parse_color_mode(mode: str) -> tuple[str, ModeInfo]:
    """`K4A_COLOR_MODE` ("MJPG_720P") -> (format "MJPG", its ModeInfo)."""
    fmt, _, res = str(mode).partition("_")
    if fmt not in COLOR_FORMATS or res not in COLOR_RESOLUTIONS:
        known = ", ".join(f"{f}_{r}" for f in COLOR_FORMATS[:1] for r in COLOR_RESOLUTIONS)
        raise K4aCalibrationError(f"unknown colour mode {mode!r} (expected <{'|'.join(COLOR_FORMATS)}>_<resolution>, "
                                  f"e.g. {known})")
    return fmt, COLOR_RESOLUTIONS[res]


def depth_mode_info(mode: str) -> ModeInfo:
    """`K4A_DEPTH_MODE` -> ModeInfo."""
    if mode not in DEPTH_MODES:
        raise K4aCalibrationError(f"unknown depth mode {mode!r} (expected one of {', '.join(DEPTH_MODES)})")
    return DEPTH_MODES[mode]


@dataclass(frozen=True)
class FactoryCamera:
    """One `CalibrationInformation.Cameras[]` block of a factory calibration.

    - `cx`, `cy`, `fx`, `fy`: normalised by the calibration size, 0-cornered;
    - `dist` (8,): OpenCV order (k1, k2, p1, p2, k3, k4, k5, k6);
    - `codx`, `cody`, `metric_radius`: kept, unused by the projection;
    - `width`, `height`: `SensorWidth`, `SensorHeight`, pixels;
    - `R` (3, 3), `t` (3,) metres: depth camera -> this camera (`Rt`).
    """

    purpose: str
    cx: float
    cy: float
    fx: float
    fy: float
    dist: np.ndarray
    codx: float
    cody: float
    metric_radius: float
    width: int
    height: int
    R: np.ndarray
    t: np.ndarray


def parse_factory_calibration(blob: dict) -> tuple[FactoryCamera, FactoryCamera]:
    """(depth camera, colour camera) of a factory `calibration.json` object."""
    try:
        cams = blob["CalibrationInformation"]["Cameras"]
    except (KeyError, TypeError):
        raise K4aCalibrationError("field 'CalibrationInformation.Cameras' is missing") from None
    out = {}
    for purpose in (PURPOSE_DEPTH, PURPOSE_COLOR):
        found = [c for c in cams if isinstance(c, dict) and c.get("Purpose") == purpose]
        if not found:
            raise K4aCalibrationError(f"no camera with Purpose {purpose!r} in CalibrationInformation.Cameras")
        out[purpose] = _parse_camera(found[0], purpose)
    return out[PURPOSE_DEPTH], out[PURPOSE_COLOR]


def _parse_camera(cam: dict, purpose: str) -> FactoryCamera:
    where = f"camera {purpose}"
    try:
        p = [float(v) for v in cam["Intrinsics"]["ModelParameters"]]
        width, height = int(cam["SensorWidth"]), int(cam["SensorHeight"])
        R = np.asarray(cam["Rt"]["Rotation"], dtype=np.float64)
        t = np.asarray(cam["Rt"]["Translation"], dtype=np.float64)
    except KeyError as exc:
        raise K4aCalibrationError(f"{where}: field {exc.args[0]!r} is missing") from None
    except (TypeError, ValueError) as exc:
        raise K4aCalibrationError(f"{where}: malformed field ({exc})") from None
    if len(p) < 14:
        raise K4aCalibrationError(f"{where}: Intrinsics.ModelParameters has {len(p)} values, expected 14 "
                                  f"(cx, cy, fx, fy, k1..k6, codx, cody, p2, p1)")
    if R.size != 9 or t.size != 3:
        raise K4aCalibrationError(f"{where}: Rt must hold 9 rotation and 3 translation values, got {R.size} and {t.size}")
    if width <= 0 or height <= 0:
        raise K4aCalibrationError(f"{where}: SensorWidth x SensorHeight must be positive, got {width} x {height}")
    cx, cy, fx, fy, k1, k2, k3, k4, k5, k6, codx, cody, p2, p1 = p[:14]
    return FactoryCamera(purpose, cx, cy, fx, fy, np.array([k1, k2, p1, p2, k3, k4, k5, k6]), codx, cody,
                         float(cam.get("MetricRadius", 0.0)), width, height, R.reshape(3, 3), t.reshape(3))


def mode_camera(cam: FactoryCamera, mode: ModeInfo) -> Intrinsics:
    """The SDK's `transformation_get_mode_specific_camera_calibration` with
    pixelised, 0-centred output: cx' = cx Wb - ox - 0.5, cy' = cy Hb - oy - 0.5,
    fx' = fx Wb, fy' = fy Hb, image (W, H); OpenCV rational distortion."""
    (wb, hb), (ox, oy), (w, h) = mode.binned, mode.crop, mode.output
    return Intrinsics(fx=cam.fx * wb, fy=cam.fy * hb, cx=cam.cx * wb - ox - 0.5, cy=cam.cy * hb - oy - 0.5,
                      width=w, height=h, dist=cam.dist.copy())


def depth_mode_intrinsics(cam: FactoryCamera, depth_mode: str) -> Intrinsics:
    """Depth/IR camera of `depth_mode` (the depth calibration must be 1024 x 1024)."""
    mode = depth_mode_info(depth_mode)
    if (cam.width, cam.height) != DEPTH_SENSOR_SIZE:
        raise K4aCalibrationError(f"depth camera: SensorWidth x SensorHeight is {cam.width} x {cam.height}, the SDK "
                                  f"requires {DEPTH_SENSOR_SIZE[0]} x {DEPTH_SENSOR_SIZE[1]}")
    return mode_camera(cam, mode)


def color_mode_intrinsics(cam: FactoryCamera, color_mode: str) -> Intrinsics:
    """Colour camera of `color_mode` ("MJPG_720P", ...). A 16:9 calibration
    (legacy) is first made 4:3 as the SDK does: normalised cx, cy, fx, fy scaled
    by 4096 x 2304, cy += 384, divided by 4096 x 3072. Any other aspect than
    16:9 or 4:3 is an error (the SDK's integer tests W*9/16 == H, W*3/4 == H)."""
    _, mode = parse_color_mode(color_mode)
    w, h = cam.width, cam.height
    if w * 9 // 16 == h:
        (wb, hb), (ox, oy), (wo, ho) = _LEGACY_16_9.binned, _LEGACY_16_9.crop, _LEGACY_16_9.output
        cam = FactoryCamera(cam.purpose, (cam.cx * wb - ox) / wo, (cam.cy * hb - oy) / ho, cam.fx * wb / wo,
                            cam.fy * hb / ho, cam.dist, cam.codx, cam.cody, cam.metric_radius, wo, ho, cam.R, cam.t)
    elif w * 3 // 4 != h:
        raise K4aCalibrationError(f"colour camera: SensorWidth x SensorHeight is {w} x {h}, an aspect ratio that is "
                                  f"neither 16:9 nor 4:3")
    return mode_camera(cam, mode)


def depth_to_color(depth: FactoryCamera, color: FactoryCamera) -> np.ndarray:
    """(4, 4) depth sensor -> colour camera, metres: Rt_color * Rt_depth^-1."""
    Td = rt_to_matrix(depth.R, depth.t)
    Tc = rt_to_matrix(color.R, color.t)
    return Tc @ np.linalg.inv(Td)


# -- the inverse, for writers -----------------------------------------------------------


def factory_camera_json(intr: Intrinsics, mode: ModeInfo, purpose: str, sensor_size: tuple[int, int],
                        camera_from_depth: np.ndarray, metric_radius: float = 0.0) -> dict:
    """A factory-style camera block whose `mode_camera(.., mode)` is `intr`.

    `intr` must be at the mode's output size; `sensor_size` (W, H) the full
    calibration size (`DEPTH_SENSOR_SIZE` or `COLOR_SENSOR_SIZE`, 4:3);
    `camera_from_depth` (4, 4) metres. Normalised and 0-cornered:
    cx_n = (cx + 0.5 + ox) / Wb, fx_n = fx / Wb (likewise y)."""
    if (intr.width, intr.height) != mode.output:
        raise ValueError(f"{purpose}: intrinsics are {intr.width} x {intr.height}, the mode records "
                         f"{mode.output[0]} x {mode.output[1]}")
    (wb, hb), (ox, oy) = mode.binned, mode.crop
    k1, k2, p1, p2, k3, k4, k5, k6 = (float(v) for v in intr.dist)
    M = np.asarray(camera_from_depth, dtype=np.float64)
    return {
        "Intrinsics": {
            "ModelParameterCount": 14,
            "ModelParameters": [(intr.cx + 0.5 + ox) / wb, (intr.cy + 0.5 + oy) / hb, intr.fx / wb, intr.fy / hb,
                                k1, k2, k3, k4, k5, k6, 0.0, 0.0, p2, p1],
            "ModelType": "CALIBRATION_LensDistortionModelBrownConrady",
        },
        "Location": "CALIBRATION_CameraLocationD0" if purpose == PURPOSE_DEPTH else "CALIBRATION_CameraLocationPV0",
        "Purpose": purpose,
        "MetricRadius": float(metric_radius),
        "Rt": {"Rotation": M[:3, :3].reshape(-1).tolist(), "Translation": M[:3, 3].tolist()},
        "SensorHeight": int(sensor_size[1]),
        "SensorWidth": int(sensor_size[0]),
        "Shutter": "CALIBRATION_ShutterTypeUndefined",
        "ThermalAdjustmentParams": {"Params": [0.0] * 12},
    }


def factory_calibration_json(depth_intr: Intrinsics, depth_mode: str, color_intr: Intrinsics, color_mode: str,
                             depth_to_color_m: np.ndarray, serial: str = "") -> dict:
    """A factory `calibration.json` object (depth 1024 x 1024, colour 4096 x 3072)
    whose mode cameras are `depth_intr` and `color_intr` (at the modes' sizes)."""
    _, cmode = parse_color_mode(color_mode)
    return {
        "CalibrationInformation": {
            "Cameras": [
                factory_camera_json(depth_intr, depth_mode_info(depth_mode), PURPOSE_DEPTH, DEPTH_SENSOR_SIZE,
                                    np.eye(4), metric_radius=1.74),
                factory_camera_json(color_intr, cmode, PURPOSE_COLOR, COLOR_SENSOR_SIZE, depth_to_color_m),
            ],
            "InertialSensors": [],
            "Metadata": {"SerialId": str(serial), "Version": {"Major": 1, "Minor": 2}},
        }
    }


__all__ = [
    "COLOR_FORMATS", "COLOR_RESOLUTIONS", "COLOR_SENSOR_SIZE", "DEPTH_MODES", "DEPTH_SENSOR_SIZE", "FactoryCamera",
    "K4aCalibrationError", "ModeInfo", "PURPOSE_COLOR", "PURPOSE_DEPTH", "color_mode_intrinsics", "depth_mode_info",
    "depth_mode_intrinsics", "depth_to_color", "factory_calibration_json", "factory_camera_json", "mode_camera",
    "parse_color_mode", "parse_factory_calibration",
]
