"""Capture timing of one simulated sequence: trigger, device clocks, dropped
frames, the marker controller and the pad's clock.

Model (docs/raw-session.md, paper "Details about Devices' Synchronization"):

- The controller emits the 30 Hz trigger: pulse k at OS time
  `trigger_origin_us + k * trigger_period_us`, k = 0 .. K-1 (K =
  `n_triggers`). Static camera c exposes `exposure_delay_us[c]` after each
  pulse, the head-mounted camera at the pulse.
- Every camera misses its first 1-3 exposures (`start_drop_range`); later
  exposures are dropped independently with probability `drop_prob` (a gap in
  the device timestamps), except around the marker switch-on/off, where a
  drop would make the first lit frame ambiguous.
- Each device stamps frames with its own clock: `device_offset_us` (random,
  large) + elapsed OS time, plus a small jitter.
- The markers are switched on at OS time t0 (~300 ms after the first pulse)
  and off at t1 (near the end). The flip-flop lights them at the next pulse,
  so every camera sees them lit in exposures `marker_on_index <= k <
  marker_off_index`. t0 and t1 are drawn at least 2 ms away from every pulse
  (more than the largest exposure delay), so "the next exposure of camera c
  after t0" is the same trigger for every camera.
- The pad delivers a grid every 1/120 s; its OS arrival stamp is
  `pad_sensor_delay_us` (8 ms) after the moment the pressure was applied.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egopressure.io.raw import MarkerLog
from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.rig.timing import RigTiming


@dataclass(frozen=True)
class CameraRecording:
    """The frames one camera delivered (N rows, aligned with frames.csv).

    - `trigger_index` (N,) int64: the trigger pulse of each file;
    - `os_exposure_us` (N,) int64: true OS time of each exposure;
    - `device_timestamp_us` (N,) int64: the device's stamp (frames.csv);
    - `device_offset_us`: device clock minus OS time at the first pulse;
    - `n_dropped_start`: exposures missing at the start (1-3);
    - `dropped` (D,) int64: trigger indices dropped after the start.
    """

    token: str
    trigger_index: np.ndarray
    os_exposure_us: np.ndarray
    device_timestamp_us: np.ndarray
    device_offset_us: int
    n_dropped_start: int
    dropped: np.ndarray


@dataclass(frozen=True)
class SequenceClock:
    """All clocks of one sequence (see the module docstring)."""

    trigger_origin_us: int
    trigger_period_us: int
    n_triggers: int
    cameras: dict[str, CameraRecording]
    marker_log: MarkerLog
    marker_on_index: int
    """First trigger whose exposures see the markers lit."""
    marker_off_index: int
    """First trigger whose exposures see the markers off again."""
    pad_os_us: np.ndarray
    """(M,) int64 OS arrival stamp of every pad grid."""
    pad_sensor_delay_us: int

    @property
    def trigger_os_us(self) -> np.ndarray:
        """(K,) int64 OS time of every trigger pulse (= head-mounted exposure)."""
        return self.trigger_origin_us + np.arange(self.n_triggers, dtype=np.int64) * self.trigger_period_us

    @property
    def pad_pressure_time_us(self) -> np.ndarray:
        """(M,) int64 OS time at which the pressure in each pad grid was applied."""
        return self.pad_os_us - self.pad_sensor_delay_us

    def marker_lit(self, k: np.ndarray | int) -> np.ndarray:
        """Whether exposures of trigger(s) `k` see the markers lit."""
        k = np.asarray(k)
        return (k >= self.marker_on_index) & (k < self.marker_off_index)

    def pad_frame_of_trigger(self) -> np.ndarray:
        """(K,) int64: for each trigger, the pad grid whose OS stamp is nearest to
        the exposure time + the sensor delay (the grid holding that moment's pressure)."""
        target = self.trigger_os_us + self.pad_sensor_delay_us
        j = np.searchsorted(self.pad_os_us, target)
        j = np.clip(j, 1, len(self.pad_os_us) - 1)
        prev_closer = (target - self.pad_os_us[j - 1]) <= (self.pad_os_us[j] - target)
        return np.where(prev_closer, j - 1, j).astype(np.int64)


def make_sequence_clock(rng: np.random.Generator, timing: RigTiming, n_triggers: int, os_start_us: int,
                        drop_prob: float = 0.01, start_drop_range: tuple[int, int] = (1, 3),
                        marker_on_ms: float = 300.0, marker_off_before_end: tuple[int, int] = (3, 6),
                        clock_jitter_us: int = 2, pad_margin_us: int = 100_000) -> SequenceClock:
    """Draw the clocks of one sequence of `n_triggers` trigger pulses starting
    at OS time `os_start_us` (the first pulse, µs)."""
    P = int(timing.trigger_period_us)
    K = int(n_triggers)
    k_on = max(int(round(marker_on_ms * 1000 / P)), start_drop_range[1] + 1)
    k_off = K - int(rng.integers(marker_off_before_end[0], marker_off_before_end[1] + 1))
    if k_off <= k_on + 1:
        raise ValueError(f"frames_per_sequence: {K} triggers leave no room for the marker on ({k_on}) / off "
                         f"({k_off}) events; use more frames or a smaller marker_on_ms")
    origin = int(os_start_us)
    margin = 2000  # µs from any pulse, > the largest exposure delay
    if P <= 2 * margin or max(timing.exposure_delay_us.values()) >= margin:
        raise ValueError("rig timing: exposure delays must stay below 2 ms of a trigger period")
    t0 = origin + (k_on - 1) * P + int(rng.integers(margin, P - margin))
    t1 = origin + (k_off - 1) * P + int(rng.integers(margin, P - margin))
    protected = {k_on - 1, k_on, k_on + 1, k_off - 1, k_off, k_off + 1}
    cams = {}
    for token in CAMERA_TOKENS:
        n0 = int(rng.integers(start_drop_range[0], start_drop_range[1] + 1))
        ks = np.arange(n0, K, dtype=np.int64)
        u = rng.random(len(ks))
        drop = (u < drop_prob) & ~np.isin(ks, list(protected)) & (ks > n0)
        kept, dropped = ks[~drop], ks[drop]
        os_exp = origin + kept * P + int(timing.exposure_delay_us[token])
        offset = int(rng.integers(10**6, 4 * 10**9))
        jitter = rng.integers(-clock_jitter_us, clock_jitter_us + 1, len(kept)) if clock_jitter_us else 0
        dev = offset + (os_exp - origin) + jitter
        cams[token] = CameraRecording(token, kept, os_exp.astype(np.int64), np.asarray(dev, dtype=np.int64),
                                      offset, n0, dropped)
    # Pad: 120 Hz from before the first pulse to after the last one.
    pad_period = 1e6 / float(timing.pad_rate_hz)
    pad_start = origin - pad_margin_us + int(rng.integers(0, int(pad_period)))
    span = (K - 1) * P + 2 * pad_margin_us
    M = int(np.ceil(span / pad_period)) + 1
    pad_os = pad_start + np.rint(np.arange(M) * pad_period).astype(np.int64)
    log = MarkerLog(t0_us=t0, t1_us=t1, trigger_origin_us=origin, trigger_period_us=P)
    return SequenceClock(origin, P, K, cams, log, k_on, k_off, pad_os, int(timing.pad_sensor_delay_us))


__all__ = ["CameraRecording", "SequenceClock", "make_sequence_clock"]
