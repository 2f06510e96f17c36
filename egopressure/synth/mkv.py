"""The simulated rig's devices as Azure Kinects that record k4arecorder MKVs.

Every device records colour in MJPG at the real rig's mode (static cameras
1440P, the head-mounted one 1080P; FORMATS.md) and depth/IR in NFOV unbinned,
down-scaled to the simulator's resolution (a track of the mode's size times
s, which `egopressure.io.k4a` reads back as the mode camera scaled by s). Its
factory calibration is what a real device stores: the full sensors (depth
1024 x 1024, colour 4096 x 3072), principal point and focal length normalised
and 0-cornered, chosen so that the SDK's mode-specific rules, followed by the
reader's down-scale, give back the simulated camera (to float64 rounding,
~1e-14 px: not every value is reachable bit for bit through the normalised
form).

Wired sync follows the rig's timing (rig.json): the head-mounted camera, which
exposes at the trigger pulse, is the MASTER; every static camera a
SUBORDINATE delayed by its `exposure_delay_us`. Depth exposes with the colour
(K4A_DEPTH_DELAY_NS 0): the simulator renders both at one instant.
"""

from __future__ import annotations

from egopressure.io.k4a import K4aDeviceConfig
from egopressure.io.k4a_calibration import COLOR_RESOLUTIONS, DEPTH_MODES, ModeInfo, factory_calibration_json
from egopressure.io.raw_writer import RecordingDevice
from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN, Intrinsics, RigCalibration
from egopressure.rig.timing import RigTiming

STATIC_COLOR_MODE = "MJPG_1440P"
"""Colour mode of the static cameras (2560 x 1440 on the real rig)."""
EGO_COLOR_MODE = "MJPG_1080P"
"""Colour mode of the head-mounted camera (1920 x 1080 on the real rig)."""
DEPTH_MODE = "NFOV_UNBINNED"
"""Depth mode of every device (640 x 576)."""


def _mode_for(intr: Intrinsics, preferred: str, modes: dict[str, ModeInfo], what: str) -> str:
    """`preferred` if the image is a down-scale of its output size, else the
    smallest mode of the same aspect that is at least as large."""
    def fits(m: ModeInfo) -> bool:
        W, H = m.output
        return intr.width * H == intr.height * W and intr.width <= W

    if fits(modes[preferred]):
        return preferred
    ok = sorted((m.output[0], name) for name, m in modes.items() if name != "PASSIVE_IR" and fits(m))
    if not ok:
        raise ValueError(f"{what}: no Azure Kinect mode has the aspect of a {intr.width} x {intr.height} image")
    return ok[0][1]


def synthetic_devices(calib: RigCalibration, timing: RigTiming) -> dict[str, RecordingDevice]:
    """Per camera token: its k4arecorder settings and factory calibration."""
    out = {}
    for t in CAMERA_TOKENS:
        cam = calib[t]
        res = _mode_for(cam.color, (EGO_COLOR_MODE if t == EGO_TOKEN else STATIC_COLOR_MODE).split("_", 1)[1],
                        COLOR_RESOLUTIONS, f"camera {t!r} colour")
        color_mode = f"MJPG_{res}"
        depth_mode = _mode_for(cam.depth, DEPTH_MODE, DEPTH_MODES, f"camera {t!r} depth")
        # the simulated cameras at the modes' full size (the tracks are down-scaled copies)
        color_full = cam.color.scaled(COLOR_RESOLUTIONS[res].output[0] / cam.color.width)
        depth_full = cam.depth.scaled(DEPTH_MODES[depth_mode].output[0] / cam.depth.width)
        delay = int(timing.exposure_delay_us[t])
        if delay < 0:
            raise ValueError(f"camera {t!r}: exposure delay {delay} µs; an Azure Kinect subordinate delay is >= 0")
        sync = "MASTER" if (t == EGO_TOKEN and delay == 0) else "SUBORDINATE"
        config = K4aDeviceConfig(color_mode, depth_mode, sync, delay if sync == "SUBORDINATE" else 0, 0, cam.serial)
        blob = factory_calibration_json(depth_full, depth_mode, color_full, color_mode, cam.depth_to_color, cam.serial)
        out[t] = RecordingDevice(config, blob)
    return out


__all__ = ["DEPTH_MODE", "EGO_COLOR_MODE", "STATIC_COLOR_MODE", "synthetic_devices"]
