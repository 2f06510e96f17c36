"""The sync stage's algorithm on plain arrays: every camera frame and the
pressure on one 30 Hz OS-time timeline.

1. Per camera, the marker-light signal over its IR frames and where the
   markers switch on and off (`signal`).
2. Per camera, device ticks -> OS time, anchored on the switch-on (`clock`),
   and the paper's check that every camera saw as many exposures between
   switch-on and switch-off as the marker log predicts.
3. The timeline: trigger pulses k (OS time trigger_origin + k * period); per
   pulse, each camera's frame that exposed for it (-1 if dropped or outside
   its recording).
4. Pressure per timeline frame (`pressure`): the pad frame nearest to the
   pulse after compensating the sensor delay (or linear interpolation), noise
   floor applied.

`synchronize` is what the store wiring (`run_sync`) calls.
"""

from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CAMERA_TOKENS, CameraCalibration
from egopressure.rig.markers import MarkerLayout
from egopressure.rig.pad import PAD_SENSOR_DELAY_US
from egopressure.sync.clock import ClockMapping, check_frame_counts, first_exposure_at_or_after, map_camera_clock
from egopressure.sync.config import SyncConfig
from egopressure.sync.pressure import PadSelection, resample_pressure, select_pad_frames
from egopressure.sync.signal import FrameSource, MarkerSwitching, SyncError, camera_light_signal, detect_switching


class MarkerLogLike(Protocol):
    """`marker_log.json` (egopressure.io.raw.MarkerLog has these fields): OS µs."""

    t0_us: int
    t1_us: int
    trigger_origin_us: int
    trigger_period_us: int


@dataclass(frozen=True)
class CameraStream:
    """One camera's input to sync.

    - `device_timestamps_us` (N,) int64: device clock of each received frame.
    - `ir`: its IR frames (N, H, W) uint16 (array, h5py dataset or lazy source),
      None if the stream is missing.
    - `calibration`: the device's calibration (static cameras: marker
      projections from `world_to_depth()` and the depth intrinsics).
    - `exposure_delay_us`: exposure delay after each trigger pulse (rig.json).
    """

    token: str
    device_timestamps_us: np.ndarray
    ir: FrameSource | None
    calibration: CameraCalibration
    exposure_delay_us: int = 0


@dataclass(frozen=True)
class PadStream:
    """The pressure pad's input to sync.

    - `os_timestamps_us` (M,) int64: host OS time at which each grid arrived.
    - `force` (M, 105, 185) float32 counts (array or h5py dataset).
    - `sensor_delay_us`: the pad's fixed delay (rig.json `pad_sensor_delay_us`).
    """

    os_timestamps_us: np.ndarray
    force: object
    sensor_delay_us: int = PAD_SENSOR_DELAY_US


@dataclass(frozen=True)
class CameraSyncReport:
    """Per camera: how its clock was aligned.

    - `clock_offset_us`: OS time - device tick, µs.
    - `first_lit_frame`, `first_dark_frame`: file indices (-1: none).
    - `frames_between_markers`: exposures from switch-on to switch-off
      measured by its ticks; `expected_frames_between_markers` from the log.
    - `dropped_frames`: exposures missing between its first and last frame.
    - `first_exposure`, `last_exposure`: trigger pulses of its first and last frame.
    - `anchor`: "switch_on" (normal) or "switch_off" (frames dropped at switch-on).
    - `light_threshold`, `light_separation`: the lit / dark split of its signal.
    - `occluded_lit_frames`: frames classified dark while the markers were on.
    - `max_tick_residual_us`: largest tick deviation from the trigger grid, µs.
    - `clock_drift_ppm`: the device clock's rate against OS time, ppm.
    """

    token: str
    clock_offset_us: int
    first_lit_frame: int
    first_dark_frame: int
    frames_between_markers: int
    expected_frames_between_markers: int
    dropped_frames: int
    first_exposure: int
    last_exposure: int
    anchor: str
    light_threshold: float
    light_separation: float
    occluded_lit_frames: int
    max_tick_residual_us: float
    clock_drift_ppm: float


@dataclass(frozen=True)
class SyncReport:
    """Summary of a sync: per camera (CAMERA_TOKENS order) and overall."""

    cameras: tuple[CameraSyncReport, ...]
    max_tick_residual_us: float
    """Largest tick -> trigger-grid rounding residual over all cameras, µs."""
    timeline: str
    """The timeline definition used (SyncConfig.timeline)."""
    pad_period_us: float
    """The pad's median frame period, µs."""
    pad_max_time_error_us: float
    """Largest |pad time (delay-compensated) - timeline time| of the chosen pad frames, µs."""
    frames_without_pressure: int
    """Timeline frames the pad stream does not cover."""

    def camera(self, token: str) -> CameraSyncReport:
        return next(c for c in self.cameras if c.token == token)

    def to_json(self) -> dict:
        """Plain JSON (non-finite numbers, e.g. the separation of noise-free levels, as null)."""

        def num(v):
            return v if not isinstance(v, float) or np.isfinite(v) else None

        return {
            "cameras": {c.token: {k: num(v) for k, v in c.__dict__.items() if k != "token"} for c in self.cameras},
            "max_tick_residual_us": self.max_tick_residual_us,
            "timeline": self.timeline,
            "pad_period_us": self.pad_period_us,
            "pad_max_time_error_us": num(self.pad_max_time_error_us),
            "frames_without_pressure": self.frames_without_pressure,
        }


@dataclass(frozen=True)
class SyncResult:
    """The synchronised sequence: T timeline frames, 8 cameras (CAMERA_TOKENS order).

    - `timestamps_us` (T,) int64: OS time of each timeline frame's trigger
      pulse (= the head-mounted camera's exposure), µs.
    - `trigger_index` (T,) int64: pulse number k (timestamps = origin + k * period).
    - `camera_frame` (T, 8) int64: each camera's frame (file index) exposed for
      the pulse, -1 where missing (dropped, or outside its recording).
    - `camera_timestamps_us` (T, 8) int64: OS time of each camera's exposure
      for the pulse (pulse + its exposure delay), whether or not it has a frame.
    - `frame_timestamps_us`: token -> (N_c,) int64, OS exposure time of every
      received frame of that camera.
    - `pad_frame` (T, 2) int64, `pad_weight` (T, 2) float32: pressure =
      w0 force[i0] + w1 force[i1] (nearest mode: (i, i), (1, 0)); -1 where
      the pad does not cover the frame.
    - `pressure_counts`, `pressure_kpa` (T, 105, 185) float32: the force grid
      (noise floor applied) in counts and kPa; NaN where there is no pad frame.
    - `report`: `SyncReport`.
    """

    timestamps_us: np.ndarray
    trigger_index: np.ndarray
    camera_frame: np.ndarray
    camera_timestamps_us: np.ndarray
    frame_timestamps_us: dict[str, np.ndarray]
    pad_frame: np.ndarray
    pad_weight: np.ndarray
    pressure_counts: np.ndarray
    pressure_kpa: np.ndarray
    report: SyncReport
    tokens: tuple[str, ...] = field(default=CAMERA_TOKENS)

    def __len__(self) -> int:
        return int(len(self.timestamps_us))

    def camera_column(self, token: str) -> np.ndarray:
        """(T,) frame index of one camera (-1 = missing)."""
        return self.camera_frame[:, self.tokens.index(token)]


def _validate(cameras: Mapping[str, CameraStream], tokens: tuple[str, ...]) -> None:
    unknown = sorted(set(cameras) - set(tokens))
    if unknown:
        raise SyncError(f"unknown camera token(s) {unknown}; expected {list(tokens)}")
    for t in tokens:
        if t not in cameras:
            raise SyncError(f"camera {t!r}: stream missing (no device timestamps or IR frames)")
        s = cameras[t]
        if s.ir is None:
            raise SyncError(f"camera {t!r}: IR stream missing")
        n_ts = len(np.asarray(s.device_timestamps_us).reshape(-1))
        if len(s.ir) != n_ts:
            raise SyncError(f"camera {t!r}: {len(s.ir)} IR frames but {n_ts} device timestamps")
        if n_ts == 0:
            raise SyncError(f"camera {t!r}: IR stream has no frames")


def synchronize(cameras: Mapping[str, CameraStream], pad: PadStream, marker_log: MarkerLogLike,
                layout: MarkerLayout, cfg: SyncConfig | None = None, progress: Progress = NULL_PROGRESS,
                signals: Mapping[str, np.ndarray] | None = None, workers: int = 1) -> SyncResult:
    """Align all cameras and the pad on the 30 Hz trigger timeline.

    - `cameras`: token -> `CameraStream`, every token of CAMERA_TOKENS.
    - `pad`: the pressure stream; `marker_log`: t0, t1 and the trigger grid.
    - `layout`: the marker positions (static cameras' marker projections).
    - `signals`: precomputed marker-light signals per token (skip step 1).
    - `workers`: threads computing the light signals (a runtime choice).

    Raises `SyncError` naming the camera or stream on bad input: a stream
    missing, markers never lit (in any camera) or lit in no frame of one,
    frame counts between the marker switches disagreeing, a device clock off
    the trigger grid.
    """
    cfg = cfg or SyncConfig()
    tokens = CAMERA_TOKENS
    _validate(cameras, tokens)
    t0, t1 = int(marker_log.t0_us), int(marker_log.t1_us)
    origin, period = int(marker_log.trigger_origin_us), int(marker_log.trigger_period_us)
    if t1 <= t0:
        raise SyncError(f"marker log: t1_us ({t1}) must be after t0_us ({t0})")
    if period <= 0:
        raise SyncError(f"marker log: trigger_period_us must be positive, got {period}")

    # 1. marker-light signals and switching
    def signal_of(t: str) -> np.ndarray:
        if signals is not None and t in signals:
            return np.asarray(signals[t], dtype=np.float64)
        return camera_light_signal(cameras[t].ir, cameras[t].calibration, layout, cfg)

    with ThreadPoolExecutor(max_workers=max(workers, 1)) as pool:
        sig = dict(zip(tokens, pool.map(signal_of, tokens) if workers > 1 else map(signal_of, tokens)))
    progress.advance("light signals", len(tokens), len(tokens))
    switching: dict[str, MarkerSwitching] = {}
    failures: dict[str, str] = {}
    for t in tokens:
        try:
            switching[t] = detect_switching(sig[t], t, cfg)
        except SyncError as exc:
            failures[t] = str(exc)
    if len(failures) == len(tokens):
        raise SyncError("markers never lit: no camera's IR frames show the markers switched on "
                        f"(cameras {', '.join(repr(t) for t in tokens)})")
    if failures:
        raise SyncError("; ".join(failures.values()))

    # 2. clocks and the frame-count check
    clocks: dict[str, ClockMapping] = {}
    for t in tokens:
        clocks[t] = map_camera_clock(cameras[t].device_timestamps_us, switching[t], t0, t1, origin, period,
                                     int(cameras[t].exposure_delay_us), t, cfg)
    check_frame_counts(clocks, switching)

    # 3. the timeline
    if cfg.timeline == "markers":
        k_start = first_exposure_at_or_after(t0, origin, period, 0)
        k_stop = first_exposure_at_or_after(t1, origin, period, 0)
    else:
        k_start = max(int(c.exposure_index[0]) for c in clocks.values())
        k_stop = min(int(c.exposure_index[-1]) for c in clocks.values()) + 1
    if k_stop <= k_start:
        raise SyncError(f"empty timeline: trigger pulses [{k_start}, {k_stop}) ('{cfg.timeline}')")
    k = np.arange(k_start, k_stop, dtype=np.int64)
    T = len(k)
    camera_frame = np.full((T, len(tokens)), -1, dtype=np.int64)
    camera_ts = np.zeros((T, len(tokens)), dtype=np.int64)
    for c, t in enumerate(tokens):
        ek = clocks[t].exposure_index
        pos = np.searchsorted(ek, k)
        hit = (pos < len(ek)) & (ek[np.minimum(pos, len(ek) - 1)] == k)
        camera_frame[hit, c] = pos[hit]
        camera_ts[:, c] = origin + k * period + int(cameras[t].exposure_delay_us)
    timestamps = origin + k * period

    # 4. pressure
    sel: PadSelection = select_pad_frames(timestamps, pad.os_timestamps_us, int(pad.sensor_delay_us), cfg)
    counts, kpa = resample_pressure(pad.force, sel, cfg)
    progress.advance("pressure", T, T)

    reports = tuple(
        CameraSyncReport(
            token=t, clock_offset_us=clocks[t].clock_offset_us, first_lit_frame=switching[t].first_lit,
            first_dark_frame=switching[t].first_dark, frames_between_markers=clocks[t].frames_between_markers,
            expected_frames_between_markers=clocks[t].expected_frames_between_markers,
            dropped_frames=clocks[t].dropped_frames, first_exposure=int(clocks[t].exposure_index[0]),
            last_exposure=int(clocks[t].exposure_index[-1]), anchor=clocks[t].anchor,
            light_threshold=switching[t].threshold, light_separation=switching[t].separation,
            occluded_lit_frames=switching[t].occluded, max_tick_residual_us=clocks[t].max_residual_us,
            clock_drift_ppm=clocks[t].clock_drift_ppm)
        for t in tokens)
    err = sel.time_error_us[sel.valid]
    report = SyncReport(reports, max(r.max_tick_residual_us for r in reports), cfg.timeline, sel.period_us,
                        float(err.max()) if len(err) else float("nan"), int(T - sel.valid.sum()))
    progress.metric("timeline_frames", T)
    progress.metric("max_tick_residual_us", report.max_tick_residual_us)
    progress.metric("dropped_frames", sum(r.dropped_frames for r in reports))
    progress.metric("frames_without_pressure", report.frames_without_pressure)
    return SyncResult(timestamps.astype(np.int64), k, camera_frame, camera_ts,
                      {t: clocks[t].os_timestamp_us for t in tokens}, sel.index, sel.weight, counts, kpa, report)
