"""Device ticks -> OS time (paper, supplementary "Details about Devices'
Synchronization in Dataset Acquisition").

Every camera is triggered by one 30 Hz signal whose pulses are at
`trigger_origin_us + k * period` in OS time; camera c exposes
`exposure_delay_us[c]` after each pulse. Its device clock has an unknown
offset, and the first 1-3 exposures of a recording are missing, so ticks alone
cannot tell which exposure a frame is. The markers switch on at OS time t0
and are visible from the next exposure of every camera: the first lit frame
is exposure k_on = the first exposure at or after t0. Every other frame is
k_on + round((tick - tick_first_lit) / period) (with the period measured in
device µs, so that a device clock running a few ppm fast or slow does not
accumulate rounding errors): dropped frames stay gaps and never shift later
frames. As a check, the markers switch off at t1, and the
exposures from switch-on to switch-off measured in ticks must equal the
count that t0, t1 and the trigger grid predict, in every camera.

If frames were dropped right at the switch-on (the frame before the first
lit one is more than a period earlier), the switch-on exposure is uncertain
and the camera is anchored on the switch-off instead (the first dark frame is
the first exposure at or after t1); if both switches are uncertain, sync fails.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from egopressure.sync.config import SyncConfig
from egopressure.sync.signal import MarkerSwitching, SyncError


def first_exposure_at_or_after(t_us: float, origin_us: int, period_us: int, delay_us: int) -> int:
    """Index k of the first exposure origin + k * period + delay >= t."""
    return int(math.ceil((t_us - origin_us - delay_us) / period_us))


@dataclass(frozen=True)
class ClockMapping:
    """One camera's frames on the trigger grid.

    - `exposure_index` (N,) int64: trigger pulse k of each received frame.
    - `os_timestamp_us` (N,) int64: OS time of each frame's exposure,
      trigger_origin + k * period + exposure_delay.
    - `clock_offset_us`: OS time minus device tick (median over frames), µs.
    - `max_residual_us`: largest |tick - fitted trigger grid| of the rounding, µs.
    - `anchor`: "switch_on" or "switch_off".
    - `frames_between_markers`: exposures from the first lit to the first dark
      frame, measured in ticks (-1 if no dark frame follows).
    - `expected_frames_between_markers`: the same count from t0, t1 and the grid.
    - `dropped_frames`: exposures missing between the first and last received frame.
    - `clock_drift_ppm`: how much faster the device clock runs than OS time, ppm.
    """

    exposure_index: np.ndarray
    os_timestamp_us: np.ndarray
    clock_offset_us: int
    max_residual_us: float
    anchor: str
    frames_between_markers: int
    expected_frames_between_markers: int
    dropped_frames: int
    clock_drift_ppm: float = 0.0


def tick_steps(ticks: np.ndarray, period_us: int, token: str, cfg: SyncConfig) -> tuple[np.ndarray, float, float]:
    """Whole trigger periods (N,) of each frame after the first, the largest
    rounding residual (µs) and the device clock's rate error (ppm).

    The device clock may run slightly fast or slow against OS time: the
    ticks are rounded with the nominal period, a line tick = a + b k is
    fitted to the result (b: the trigger period in device µs), and the
    rounding is repeated with it. Raises if the clock is not monotonic or
    strays from the grid."""
    t = np.asarray(ticks, dtype=np.int64)
    if t.ndim != 1 or len(t) == 0:
        raise SyncError(f"camera {token!r}: device timestamps must be a non-empty (N,) array")
    rel = (t - t[0]).astype(np.float64)
    step = float(period_us)
    k = np.rint(rel / step).astype(np.int64)
    a = 0.0
    for _ in range(2):
        if len(t) > 1 and k[-1] > k[0]:
            step, a = np.polyfit(k.astype(np.float64), rel, 1)
        k = np.rint((rel - a) / step).astype(np.int64)
        k -= k[0]
    resid = np.abs(rel - a - k * step)
    max_res = float(resid.max())
    if len(k) > 1 and np.any(np.diff(k) < 1):
        bad = int(np.nonzero(np.diff(k) < 1)[0][0]) + 1
        raise SyncError(f"camera {token!r}: device timestamps not increasing by whole trigger periods "
                        f"at frame {bad} ({int(t[bad - 1])} -> {int(t[bad])} µs)")
    if max_res > cfg.max_tick_residual * period_us:
        bad = int(np.argmax(resid))
        raise SyncError(f"camera {token!r}: device tick of frame {bad} is {max_res:.0f} µs off the "
                        f"{period_us} µs trigger grid (> max_tick_residual = {cfg.max_tick_residual} periods)")
    return k, max_res, (step / period_us - 1.0) * 1e6


def map_camera_clock(ticks: np.ndarray, switching: MarkerSwitching, t0_us: int, t1_us: int, origin_us: int,
                     period_us: int, delay_us: int, token: str, cfg: SyncConfig | None = None) -> ClockMapping:
    """OS time of every frame of one camera from its device ticks (N,) µs and
    where its markers switch (`detect_switching`)."""
    cfg = cfg or SyncConfig()
    k_rel, max_res, drift_ppm = tick_steps(ticks, period_us, token, cfg)
    k_on = first_exposure_at_or_after(t0_us, origin_us, period_us, delay_us)
    k_off = first_exposure_at_or_after(t1_us, origin_us, period_us, delay_us)
    expected = k_off - k_on
    fl, ll, fd = switching.first_lit, switching.last_lit, switching.first_dark
    on_certain = fl > 0 and k_rel[fl] - k_rel[fl - 1] == 1
    off_certain = fd >= 0 and k_rel[fd] - k_rel[ll] == 1
    if on_certain:
        anchor, k = "switch_on", k_rel - k_rel[fl] + k_on
    elif off_certain:
        anchor, k = "switch_off", k_rel - k_rel[fd] + k_off
    else:
        why_on = "its first frame is already lit" if fl == 0 else "frames were dropped at the switch-on"
        why_off = "the stream ends with the markers lit" if fd < 0 else "frames were dropped at the switch-off"
        raise SyncError(f"camera {token!r}: cannot anchor its clock on the markers: {why_on} and {why_off}")
    measured = int(k_rel[fd] - k_rel[fl]) if fd >= 0 else -1
    os_us = origin_us + k * period_us + delay_us
    offset = int(np.median(os_us - np.asarray(ticks, dtype=np.int64)))
    dropped = int(k_rel[-1] - (len(k_rel) - 1))
    return ClockMapping(k.astype(np.int64), os_us.astype(np.int64), offset, max_res, anchor, measured, expected,
                        dropped, float(drift_ppm))


def check_frame_counts(mappings: dict[str, ClockMapping], switchings: dict[str, MarkerSwitching]) -> None:
    """The paper's verification: between switch-on and switch-off every camera
    saw as many exposures as the marker log predicts (equal for all cameras
    unless t0 or t1 falls between two cameras' exposures of one pulse). With a
    drop at one switch, the count there is only bounded: the switch exposure
    lies after the last frame before it. Raises listing every camera's counts."""
    bad = []
    for token, m in mappings.items():
        s = switchings[token]
        k = m.exposure_index
        k_on_seen, k_last_lit = int(k[s.first_lit]), int(k[s.last_lit])
        k_off_seen = int(k[s.first_dark]) if s.first_dark >= 0 else None
        # the switch-on exposure is in (k[first_lit - 1], k[first_lit]], the switch-off in (k[last_lit], k[first_dark]]
        on_lo = int(k[s.first_lit - 1]) + 1 if s.first_lit > 0 else None
        ok = True
        if m.anchor == "switch_on":
            lo = k_last_lit + 1 - k_on_seen
            hi = (k_off_seen - k_on_seen) if k_off_seen is not None else None
            ok = m.expected_frames_between_markers >= lo and (hi is None or m.expected_frames_between_markers <= hi)
        else:
            lo = k_off_seen - k_on_seen
            hi = (k_off_seen - on_lo) if on_lo is not None else None
            ok = m.expected_frames_between_markers >= lo and (hi is None or m.expected_frames_between_markers <= hi)
        if not ok:
            bad.append(token)
    if bad:
        counts = ", ".join(f"{t}: {m.frames_between_markers} (expected {m.expected_frames_between_markers})"
                           for t, m in mappings.items())
        raise SyncError(f"frame counts between marker switch-on and switch-off disagree in camera(s) "
                        f"{', '.join(repr(t) for t in bad)}; per camera: {counts}")
