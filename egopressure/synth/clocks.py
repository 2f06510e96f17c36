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
- Each camera stamps frames with its own clock: `device_offset_us` (random,
  large) + the elapsed OS time scaled by (1 + `drift_ppm` 1e-6) (its crystal
  runs a few ppm fast or slow), plus a per-frame jitter (`ClockErrorConfig`).
  The exposures themselves follow the trigger exactly (`os_exposure_us`, the
  ground truth).
- The markers are switched on at OS time t0 (~300 ms after the first pulse)
  and off at t1 (near the end). The flip-flop lights them at the next pulse,
  so every camera sees them lit in exposures `marker_on_index <= k <
  marker_off_index`. t0 and t1 are drawn at least 2 ms away from every pulse
  (more than the largest exposure delay), so "the next exposure of camera c
  after t0" is the same trigger for every camera.
- The pad delivers a grid every 1/120 s of its own clock, which runs
  `pad_drift_ppm` fast or slow (so the true grid period is 8333.3 µs x
  (1 - drift 1e-6): the truth and the OS stamps both show it); a grid
  arrives `pad_sensor_delay_us` (8 ms) after the moment its pressure was
  applied (`pad_os_us`, exact), and the host stamps it on arrival with a
  jitter (USB and scheduling latency): `pad_stamp_us`, what the raw session
  records.

Errors: `ClockErrorConfig` sets the drifts and jitters. A device's drift is
a property of its crystal, drawn once per session (`draw_clock_drifts`);
the jitter is drawn per sample. Jitter is Gaussian, truncated at 3 standard
deviations (so stamps stay strictly increasing and within the sync's
tolerance), rounded to whole µs. The ground truth (`trigger_os_us`,
`os_exposure_us`, `pad_os_us`, `pad_pressure_time_us`) never carries them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field

from egopressure.configbase import ConfigBase
from egopressure.io.raw import MarkerLog
from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.rig.timing import RigTiming


JITTER_TRUNCATION = 3.0
"""Jitter draws are clipped to this many standard deviations."""
PAD_CLOCK = "pad"
"""Key of the pad's clock in `draw_clock_drifts`' result (cameras use their tokens)."""


class ClockErrorConfig(ConfigBase):
    """Device clock errors of the simulated rig (see the module docstring).
    All-zero: every device stamps the exact OS time of its samples (+ its offset)."""

    camera_drift_ppm: float = Field(20.0, ge=0, le=1000)
    """Each camera's device clock runs fast or slow by a rate error drawn
    uniformly in [-camera_drift_ppm, +camera_drift_ppm], parts per million
    (one draw per camera and session)."""
    camera_jitter_us: float = Field(100.0, ge=0, le=5000)
    """Standard deviation of the per-frame jitter of a camera's device
    timestamps, µs (Gaussian, truncated at 3 standard deviations)."""
    pad_drift_ppm: float = Field(20.0, ge=0, le=1000)
    """The pad's sample clock runs fast or slow by a rate error drawn
    uniformly in [-pad_drift_ppm, +pad_drift_ppm], ppm (one draw per session)."""
    pad_jitter_us: float = Field(500.0, ge=0, le=1000)
    """Standard deviation of the jitter of the host's OS arrival stamp of
    each pad grid, µs (Gaussian, truncated at 3 standard deviations; at most
    1000 µs so that stamps 8.3 ms apart stay increasing)."""

    @property
    def is_zero(self) -> bool:
        """True when no device clock has an error."""
        return all(v == 0 for v in self.model_dump().values())


def draw_clock_drifts(cfg: ClockErrorConfig, rng: np.random.Generator) -> dict[str, float]:
    """Rate error, ppm, of every camera's clock (keyed by token) and of the
    pad's (`PAD_CLOCK`): uniform in +- the configured bound."""
    u = rng.uniform(-1.0, 1.0, len(CAMERA_TOKENS) + 1)
    out = {t: float(cfg.camera_drift_ppm * u[i]) for i, t in enumerate(CAMERA_TOKENS)}
    out[PAD_CLOCK] = float(cfg.pad_drift_ppm * u[-1])
    return out


@dataclass(frozen=True)
class ClockErrors:
    """The clock errors of one sequence: `drift_ppm` per camera token and
    `PAD_CLOCK` (`draw_clock_drifts`), jitter standard deviations (µs) and the
    Generator the jitter is drawn from (its own stream, so that the errors
    change no other draw)."""

    drift_ppm: Mapping[str, float]
    camera_jitter_us: float
    pad_jitter_us: float
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    @staticmethod
    def none() -> "ClockErrors":
        """No error: exact device clocks."""
        return ClockErrors({t: 0.0 for t in (*CAMERA_TOKENS, PAD_CLOCK)}, 0.0, 0.0)

    def jitter(self, std_us: float, n: int) -> np.ndarray:
        """(n,) int64 jitter, µs: N(0, std^2) truncated at JITTER_TRUNCATION std, rounded."""
        if std_us <= 0:
            return np.zeros(n, dtype=np.int64)
        j = np.clip(self.rng.normal(0.0, std_us, n), -JITTER_TRUNCATION * std_us, JITTER_TRUNCATION * std_us)
        return np.rint(j).astype(np.int64)


@dataclass(frozen=True)
class CameraRecording:
    """The frames one camera delivered (N rows, aligned with frames.csv).

    - `trigger_index` (N,) int64: the trigger pulse of each file;
    - `os_exposure_us` (N,) int64: true OS time of each exposure;
    - `device_timestamp_us` (N,) int64: the device's stamp (frames.csv);
    - `device_offset_us`: device clock minus OS time at the first pulse;
    - `drift_ppm`: how much faster the device clock runs than OS time, ppm;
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
    drift_ppm: float = 0.0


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
    """(M,) int64 true OS arrival time of every pad grid (exact)."""
    pad_sensor_delay_us: int
    pad_stamp_us: np.ndarray | None = None
    """(M,) int64 the host's OS stamp of every pad grid (arrival + jitter), what
    the raw session records; None: the exact arrival times."""
    pad_drift_ppm: float = 0.0
    """How much faster the pad's sample clock runs than OS time, ppm."""

    @property
    def pad_recorded_us(self) -> np.ndarray:
        """(M,) int64 the pad stamps the raw session records (`pad_stamp_us`, or the exact arrivals)."""
        return self.pad_os_us if self.pad_stamp_us is None else self.pad_stamp_us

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
                        errors: ClockErrors | None = None, pad_margin_us: int = 100_000) -> SequenceClock:
    """Draw the clocks of one sequence of `n_triggers` trigger pulses starting
    at OS time `os_start_us` (the first pulse, µs). `errors`: the device
    clocks' drift and jitter (None: exact clocks); drops, offsets and marker
    times come from `rng`, the jitter from `errors.rng`."""
    errors = errors or ClockErrors.none()
    missing = [t for t in (*CAMERA_TOKENS, PAD_CLOCK) if t not in errors.drift_ppm]
    if missing:
        raise ValueError(f"clock errors: drift_ppm has no entry for {missing}")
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
        drift = float(errors.drift_ppm[token])
        elapsed = (os_exp - origin).astype(np.int64)
        dev = offset + elapsed + np.rint(elapsed * (drift * 1e-6)).astype(np.int64)
        dev = dev + errors.jitter(errors.camera_jitter_us, len(kept))
        cams[token] = CameraRecording(token, kept, os_exp.astype(np.int64), np.asarray(dev, dtype=np.int64),
                                      offset, n0, dropped, drift)
    # Pad: 120 Hz from before the first pulse to after the last one.
    pad_period = 1e6 / float(timing.pad_rate_hz)
    pad_start = origin - pad_margin_us + int(rng.integers(0, int(pad_period)))
    span = (K - 1) * P + 2 * pad_margin_us
    M = int(np.ceil(span / pad_period)) + 1
    pad_drift = float(errors.drift_ppm[PAD_CLOCK])
    true_period = pad_period / (1.0 + pad_drift * 1e-6)  # a fast clock ticks its 1/120 s sooner
    pad_os = pad_start + np.rint(np.arange(M) * true_period).astype(np.int64)
    pad_stamp = None
    if errors.pad_jitter_us > 0:
        pad_stamp = pad_os + errors.jitter(errors.pad_jitter_us, M)
        if np.any(np.diff(pad_stamp) <= 0):
            raise ValueError(f"clock errors: pad_jitter_us = {errors.pad_jitter_us} makes pad stamps "
                             f"non-increasing (period {true_period:.0f} µs)")
    log = MarkerLog(t0_us=t0, t1_us=t1, trigger_origin_us=origin, trigger_period_us=P)
    return SequenceClock(origin, P, K, cams, log, k_on, k_off, pad_os, int(timing.pad_sensor_delay_us),
                         pad_stamp, pad_drift)


__all__ = ["CameraRecording", "ClockErrorConfig", "ClockErrors", "JITTER_TRUNCATION", "PAD_CLOCK", "SequenceClock",
           "draw_clock_drifts", "make_sequence_clock"]
