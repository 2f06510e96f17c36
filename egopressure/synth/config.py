"""`SimConfig`: everything the rig simulator's output depends on.

Presets (`SIM_PRESETS`, `sim_preset(name)`):

- ``demo``: the default demo session: one participant, the right hand, the
  calibration routine plus ``press_palm_low`` and ``index_press_high``, 60
  frames each, at the default resolution (colour 640 x 360 / 480 x 270,
  depth 320 x 288);
- ``tiny``: a small, fast session for tests (16 frames, colour 320 x 180 /
  240 x 135, depth 160 x 144).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from egopressure.configbase import ConfigBase
from egopressure.synth.calibration_error import CalibrationErrorConfig
from egopressure.synth.clocks import ClockErrorConfig
from egopressure.synth.motion import GESTURES
from egopressure.synth.scene import PAD_TEXTURES


class SimConfig(ConfigBase):
    """The rig simulator's configuration (same config + seed -> byte-identical session)."""

    seed: int = 0
    """Seed of every random draw (rig, participants, motion, noise)."""
    session_id: str = "synthetic-session"
    """`session.json` session name."""
    created_utc: str = "2026-01-15T10:00:00Z"
    """Timestamp written into session.json / COMPLETE (fixed: no wall-clock in files)."""
    os_start_utc: str = "2026-01-15T10:00:00Z"
    """OS (PTP) time of the first sequence's first trigger pulse; later sequences follow at 60 s steps."""
    participants: int = Field(1, ge=1, le=99)
    """Number of participants (ids p_001, p_002, ...)."""
    hands: tuple[Literal["right", "left"], ...] = ("right",)
    """Hands recorded per participant, in order."""
    calibration: bool = True
    """Record the calibration routine (the beta-calibration sequence) first for every participant and hand."""
    gestures: tuple[str, ...] = ("press_palm_low", "index_press_high")
    """Gesture sequences per participant and hand (`egopressure.synth.motion.GESTURES`)."""
    frames_per_sequence: int = Field(60, ge=13)
    """Trigger pulses per sequence (30 Hz); each camera records them minus its dropped frames."""
    calibration_frames: int | None = Field(None, ge=13)
    """Trigger pulses of the calibration routine (None: frames_per_sequence)."""
    repetitions: int = Field(2, ge=1)
    """Repetitions of a gesture per sequence (the paper: 5 single-touch, 3 sequential; fewer fit short sequences)."""
    color_scale: float = Field(0.25, gt=0, le=1)
    """Colour image scale relative to the real rig (2560 x 1440 static, 1920 x 1080 head-mounted)."""
    depth_scale: float = Field(0.5, gt=0, le=1)
    """Depth/IR image scale relative to the Azure Kinect NFOV unbinned mode (640 x 576)."""
    distortion: float = Field(1.0, ge=0)
    """Scale of every sensor's lens distortion (0: ideal pinhole cameras)."""
    textures: tuple[Literal["white", "green", "dark_wood", "light_wood"], ...] = PAD_TEXTURES
    """Pad overlays, assigned to participants in turn."""
    jpeg_quality: int = Field(90, ge=50, le=100)
    """JPEG quality of the colour frames."""
    drop_prob: float = Field(0.01, ge=0, le=0.2)
    """Probability that a camera drops an exposure after its start (a gap in its device clock)."""
    start_drops: tuple[int, int] = (1, 3)
    """Range of exposures every camera misses at the start of a recording."""
    marker_on_ms: float = Field(300.0, gt=0)
    """When the IR markers are switched on after the first trigger, ms (they light at the next pulse)."""
    clock_error: ClockErrorConfig = Field(default_factory=ClockErrorConfig)
    """Device clock errors written into the raw timestamps (the ground-truth timeline stays exact):
    camera_drift_ppm (each camera's clock rate error, uniform in +-, ppm; default 20), camera_jitter_us
    (per-frame jitter std, µs; 100), pad_drift_ppm (the pad's sample clock, ppm; 20), pad_jitter_us
    (the pad's OS arrival stamp jitter std, µs; 500). See `egopressure.synth.clocks.ClockErrorConfig`."""
    calibration_error: CalibrationErrorConfig = Field(default_factory=CalibrationErrorConfig)
    """Error of the written rig files against the cameras and markers the session is rendered with
    (images, depth, pressure and ground truth use the exact ones): intrinsics_focal_rel (std, relative),
    principal_point_px (std per axis, real-sensor pixels), rotation_deg and translation_mm (static poses,
    std per axis), pad_registration_mm, pad_rotation_deg and marker_position_mm (markers.json, std).
    Defaults: ~0.4 px RMS reprojection in the hand's workspace at color_scale 0.25, ~1 mm marker RMS.
    All zero: the rig files are the rendering cameras. See `egopressure.synth.calibration_error`."""
    color_noise: float = Field(1.0, ge=0)
    """Colour sensor noise scale (1: ~1.6/255 std)."""
    depth_noise: float = Field(1.0, ge=0)
    """Depth noise scale (1: ~1.5 mm at 0.5 m)."""
    depth_holes: float = Field(1.0, ge=0)
    """Scale of the invalid depth pixels (discontinuities, flying pixels, dropouts)."""
    ir_noise: float = Field(1.0, ge=0)
    """IR shot noise scale."""
    blur_sigma_px: float = Field(0.6, ge=0)
    """Optical blur of the colour images, pixels."""
    pad_noise: float = Field(1.0, ge=0)
    """Pad noise scale (gain noise and spurious readings below the 0.5 kPa floor)."""
    forearm: bool = True
    """Render the black-stocking forearm attached at the wrist (images only; masks stay hand-only)."""
    pose_noise: float = Field(0.4, ge=0)
    """Per-repetition articulation noise, in units of `egopressure.hand.poses.NOISE_STD_DEG`."""
    hand_surface: Literal["fine", "fitter"] = "fitter"
    """The rendered hand: "fitter" (the fitter's own 778-vertex model, exactly representable) or "fine"
    (`egopressure.synth.fine_hand`: ~5x the vertices, its own skeleton and skinning, nails, creases, tissue
    bulging under contact; ground truth in the `surface/` group)."""
    workers: int = Field(2, ge=0)
    """Rendering processes (0 or 1: render in this process). The output does not depend on it."""

    @field_validator("gestures")
    @classmethod
    def _known_gestures(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [g for g in v if g not in GESTURES or g == "calibration_routine"]
        if unknown:
            raise ValueError(f"gestures: unknown gesture(s) {unknown}; known: {sorted(set(GESTURES) - {'calibration_routine'})}")
        return v

    @model_validator(mode="after")
    def _check(self) -> "SimConfig":
        if not self.hands:
            raise ValueError("hands: at least one hand")
        if len(set(self.hands)) != len(self.hands):
            raise ValueError(f"hands: repeated hand in {self.hands}")
        if not self.textures:
            raise ValueError("textures: at least one pad texture")
        lo, hi = self.start_drops
        if not 0 <= lo <= hi:
            raise ValueError(f"start_drops: need 0 <= low <= high, got {self.start_drops}")
        if not (self.gestures or self.calibration):
            raise ValueError("gestures: no sequences (empty gestures and calibration off)")
        return self

    def texture_of(self, participant_index: int) -> str:
        """The pad overlay of participant `participant_index` (0-based)."""
        return self.textures[participant_index % len(self.textures)]


SIM_PRESETS: dict[str, SimConfig] = {
    "demo": SimConfig(),
    "tiny": SimConfig(frames_per_sequence=16, repetitions=1, color_scale=0.125, depth_scale=0.25,
                      marker_on_ms=150.0, gestures=("index_press_high",), workers=1, jpeg_quality=85),
}
"""Named configurations (see the module docstring)."""


def sim_preset(name: str, **overrides) -> SimConfig:
    """The preset `name` with field overrides (validated)."""
    try:
        base = SIM_PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown simulator preset {name!r}; known: {sorted(SIM_PRESETS)}") from None
    return SimConfig.model_validate({**base.model_dump(), **overrides})


__all__ = ["SIM_PRESETS", "SimConfig", "sim_preset"]
