"""Pressure on the camera timeline: the pad frame for each timeline frame.

The Sensel Morph runs at 120 Hz with a fixed sensor delay: the grid that
arrives at OS time t holds the pressure applied at t - delay (8 ms). Each
timeline frame takes the pad frame whose (delay-compensated) time is nearest
to the frame's reference time, or interpolates linearly between the two pad
frames around it; readings below the noise floor are zeroed.

The OS arrival stamps carry the USB delivery's jitter (a few hundred µs),
while the pad samples on its own clock at a constant rate. By default
(`SyncConfig.pad_clock = "line"`) the frames' times are a least-squares line
through the stamps against the frame count (`pad_clock_line`; a dropped frame
is a gap of a whole number of periods), which removes the jitter and keeps
the clock's drift against the OS clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egopressure.rig.pad import GRID_COLS, GRID_ROWS, apply_noise_floor, counts_to_kpa
from egopressure.sync.config import SyncConfig
from egopressure.sync.signal import SyncError


@dataclass(frozen=True)
class PadSelection:
    """Pad frames for T timeline frames.

    - `index` (T, 2) int64 and `weight` (T, 2) float32: pressure =
      weight[:, 0] x force[index[:, 0]] + weight[:, 1] x force[index[:, 1]];
      in 'nearest' mode both indices are the nearest frame, weights (1, 0).
      -1 (weights 0) where the pad does not cover the frame.
    - `nearest` (T,) int64: the nearest pad frame (-1 where not covered).
    - `time_error_us` (T,): |pad time (delay-compensated) - reference time| of
      the nearest frame, µs (NaN where not covered).
    - `period_us`: the pad's median frame period, µs.
    """

    index: np.ndarray
    weight: np.ndarray
    nearest: np.ndarray
    time_error_us: np.ndarray
    period_us: float

    @property
    def valid(self) -> np.ndarray:
        """(T,) bool: the frame has pressure."""
        return self.index[:, 0] >= 0


def pad_clock_line(stamps_us: np.ndarray) -> np.ndarray:
    """(M,) µs: the least-squares line through increasing stamps (M,) µs
    against their frame count, the count stepping by the whole number of
    median periods between neighbours (so dropped frames keep their slots)."""
    t = np.asarray(stamps_us, dtype=np.float64)
    period = float(np.median(np.diff(t)))
    count = np.concatenate([[0], np.cumsum(np.maximum(1, np.rint(np.diff(t) / period)))])
    slope, intercept = np.polyfit(count, t, 1)
    return intercept + slope * count


def select_pad_frames(reference_us: np.ndarray, pad_os_us: np.ndarray, sensor_delay_us: int,
                      cfg: SyncConfig | None = None) -> PadSelection:
    """Pad frames for reference times (T,) µs, from the pad's OS arrival
    timestamps (M,) µs and its sensor delay (µs); the frames' times per
    `cfg.pad_clock`."""
    cfg = cfg or SyncConfig()
    ref = np.asarray(reference_us, dtype=np.float64)
    pad = np.asarray(pad_os_us, dtype=np.float64)
    if pad.ndim != 1 or len(pad) < 2:
        raise SyncError(f"pressure stream: needs at least 2 frames with OS timestamps, got {len(pad)}")
    if np.any(np.diff(pad) <= 0):
        raise SyncError("pressure stream: OS timestamps must increase")
    if cfg.pad_clock == "line":
        pad = pad_clock_line(pad)
    applied = pad - sensor_delay_us  # when the pressure in each grid was applied
    period = float(np.median(np.diff(applied)))
    T = len(ref)
    hi = np.clip(np.searchsorted(applied, ref), 1, len(applied) - 1)
    lo = hi - 1
    nearest = np.where(np.abs(applied[lo] - ref) <= np.abs(applied[hi] - ref), lo, hi)
    err = np.abs(applied[nearest] - ref)
    covered = err <= cfg.pad_max_offset * period
    nearest = np.where(covered, nearest, -1)
    index = np.full((T, 2), -1, dtype=np.int64)
    weight = np.zeros((T, 2), dtype=np.float32)
    if cfg.pad_mode == "nearest":
        index[covered] = nearest[covered, None]
        weight[covered, 0] = 1.0
    else:
        gap = applied[hi] - applied[lo]
        inside = (applied[lo] <= ref) & (ref <= applied[hi]) & (gap <= 2 * cfg.pad_max_offset * period)
        w1 = np.where(inside, (ref - applied[lo]) / np.where(gap > 0, gap, 1.0), 0.0)
        index[inside, 0], index[inside, 1] = lo[inside], hi[inside]
        weight[inside, 0], weight[inside, 1] = 1.0 - w1[inside], w1[inside]
    return PadSelection(index, weight, nearest, np.where(covered, err, np.nan), period)


def _gather(force, rows: np.ndarray) -> np.ndarray:
    """force[rows] for increasing or repeated rows, from an array or an h5py dataset."""
    if len(rows) == 0:
        return np.zeros((0, GRID_ROWS, GRID_COLS), np.float32)
    uniq, inv = np.unique(rows, return_inverse=True)
    block = np.asarray(force[uniq] if isinstance(force, np.ndarray) else force[uniq.tolist()], dtype=np.float32)
    return block[inv]


def resample_pressure(force, selection: PadSelection, cfg: SyncConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Force grids on the timeline: (counts, kPa), each (T, 105, 185) float32,
    readings below the noise floor zeroed, NaN where the pad has no frame."""
    cfg = cfg or SyncConfig()
    shape = getattr(force, "shape", None)
    if shape is None or len(shape) != 3 or tuple(shape[1:]) != (GRID_ROWS, GRID_COLS):
        raise SyncError(f"pressure stream: force must be (M, {GRID_ROWS}, {GRID_COLS}) counts, got {shape}")
    T = len(selection.index)
    counts = np.full((T, GRID_ROWS, GRID_COLS), np.nan, dtype=np.float32)
    ok = selection.valid
    if ok.any():
        i0 = selection.index[ok, 0]
        g = _gather(force, i0) * selection.weight[ok, 0, None, None]
        two = ok & (selection.weight[:, 1] > 0)
        if two.any():
            rows = np.nonzero(two[ok])[0]
            g[rows] += _gather(force, selection.index[two, 1]) * selection.weight[two, 1, None, None]
        counts[ok] = apply_noise_floor(g, cfg.noise_floor_kpa)
    return counts, counts_to_kpa(counts)
