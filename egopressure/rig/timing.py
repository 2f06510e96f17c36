"""Rig timing: the shared 30 Hz trigger, per-camera exposure delays, pad rate."""

from __future__ import annotations

from dataclasses import dataclass, field

from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.rig.pad import PAD_RATE_HZ, PAD_SENSOR_DELAY_US


@dataclass(frozen=True)
class RigTiming:
    """`rig/rig.json` of a raw session (docs/raw-session.md).

    - `trigger_period_us`: period of the 30 Hz trigger, µs.
    - `exposure_delay_us`: per camera token, delay of its exposure after each
      trigger pulse, µs (static cameras are staggered to avoid IR interference).
    """

    trigger_period_us: int = 33333
    exposure_delay_us: dict[str, int] = field(
        default_factory=lambda: {t: (0 if t == "d" else 160 * int(t)) for t in CAMERA_TOKENS})
    camera_rate_hz: float = 30.0
    pad_rate_hz: float = PAD_RATE_HZ
    pad_sensor_delay_us: int = PAD_SENSOR_DELAY_US

    def __post_init__(self) -> None:
        missing = [t for t in CAMERA_TOKENS if t not in self.exposure_delay_us]
        if missing:
            raise ValueError(f"rig.json: exposure_delay_us is missing camera(s) {missing}")
        if self.trigger_period_us <= 0:
            raise ValueError(f"rig.json: trigger_period_us must be positive, got {self.trigger_period_us}")

    def to_json(self) -> dict:
        return {
            "trigger_period_us": int(self.trigger_period_us),
            "exposure_delay_us": {t: int(self.exposure_delay_us[t]) for t in CAMERA_TOKENS},
            "camera_rate_hz": float(self.camera_rate_hz),
            "pad_rate_hz": float(self.pad_rate_hz),
            "pad_sensor_delay_us": int(self.pad_sensor_delay_us),
        }

    @staticmethod
    def from_json(d: dict) -> "RigTiming":
        try:
            return RigTiming(
                trigger_period_us=int(d["trigger_period_us"]),
                exposure_delay_us={str(k): int(v) for k, v in d["exposure_delay_us"].items()},
                camera_rate_hz=float(d.get("camera_rate_hz", 30.0)),
                pad_rate_hz=float(d.get("pad_rate_hz", PAD_RATE_HZ)),
                pad_sensor_delay_us=int(d.get("pad_sensor_delay_us", PAD_SENSOR_DELAY_US)),
            )
        except KeyError as exc:
            raise ValueError(f"rig.json: field {exc.args[0]!r} is missing") from None
