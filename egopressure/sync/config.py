"""Configuration of the sync stage (marker-based clock alignment, pressure resampling)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from egopressure.configbase import ConfigBase
from egopressure.rig.pad import NOISE_FLOOR_KPA


class SyncConfig(ConfigBase):
    """Sync: every camera frame and pad frame on one 30 Hz OS-time timeline."""

    # -- marker light signal ---------------------------------------------------
    marker_window_px: int = Field(3, ge=0)
    """Static cameras: half-size (pixels) of the window around each marker's
    projection in which its peak intensity is taken (projection and
    calibration error plus the spot radius)."""
    marker_ring_px: int = Field(4, ge=1)
    """Static cameras: width (pixels) of the ring around that window whose
    median is the marker's local background."""
    min_lit_markers: int = Field(3, ge=1)
    """Frame signal of a static camera: the `min_lit_markers`-th largest local
    contrast among its markers, so that markers hidden by the hand (or out of
    view) do not darken a lit frame while this many stay visible."""
    edge_margin_px: int = Field(2, ge=0)
    """Markers projecting closer than this to the image border are not used."""
    spot_radius_px: int = Field(3, ge=1)
    """Head-mounted camera (its pose is unknown at sync time): radius of the
    white top-hat that keeps spots of up to this size; the frame signal is
    the mean of the `min_lit_markers` x `spot_pixels` brightest top-hat pixels."""
    spot_pixels: int = Field(4, ge=1)
    """Pixels counted per lit marker in the head-mounted camera's signal."""
    min_separation: float = Field(6.0, gt=0)
    """The lit and dark classes of a camera's signal (two-level Otsu split over
    its frames) must be this far apart: (mean_lit - mean_dark) over the sum of
    the two classes' standard deviations. Below it the markers count as never
    lit in that camera."""

    # -- clocks ------------------------------------------------------------------
    max_tick_residual: float = Field(0.25, gt=0, lt=0.5)
    """Largest deviation of a device tick from the trigger grid it is rounded
    to, as a fraction of the trigger period; beyond, the camera's clock is
    inconsistent with the trigger and sync fails."""

    # -- timeline ------------------------------------------------------------------
    timeline: Literal["markers", "common"] = "markers"
    """'markers': the trigger pulses from the first exposure with the markers on
    to the last before they switch off (the frames where the head camera can be
    tracked); 'common': every pulse that all cameras' received frames span."""

    # -- pressure ------------------------------------------------------------------
    pad_mode: Literal["nearest", "linear"] = "nearest"
    """Pressure per timeline frame: the pad frame nearest in (delay-compensated)
    time, or linear interpolation of the two pad frames around it."""
    pad_clock: Literal["line", "stamps"] = "line"
    """The pad frames' times: 'line', a least-squares line through the OS
    arrival stamps against the frame count (the pad samples on its own
    crystal clock; the USB arrival stamps jitter by ~0.5 ms, enough to pick the
    neighbouring 8.3 ms frame when a frame falls halfway); 'stamps', the
    arrival stamps as they are."""
    pad_max_offset: float = Field(1.0, gt=0)
    """A timeline frame gets no pressure (NaN, pad index -1) when the nearest
    pad frame is further than this many pad periods away (pad stream not
    covering it, or pad frames dropped); for 'linear' it bounds the gap
    between the two interpolated frames (x 2)."""
    noise_floor_kpa: float = Field(NOISE_FLOOR_KPA, ge=0)
    """Readings below this pressure are zeroed (paper: sensor noise below 0.5 kPa)."""
