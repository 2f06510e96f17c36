"""egopressure.sync.pressure: the pad frame per timeline frame, delay, noise floor."""

import numpy as np
import pytest

from egopressure.rig.pad import GRID_COLS, GRID_ROWS, KPA_PER_COUNT
from egopressure.sync.config import SyncConfig
from egopressure.sync.pressure import resample_pressure, select_pad_frames
from egopressure.sync.signal import SyncError

PAD_P = 1e6 / 120


def pad(M=60, start=0.0, delay=8000):
    applied = start + np.arange(M) * PAD_P
    return applied, np.rint(applied + delay).astype(np.int64)


def test_nearest_frame_after_delay_compensation():
    applied, os_ts = pad()
    ref = np.array([0.0, 3000, 4500, 100000, 200000])
    sel = select_pad_frames(ref, os_ts, 8000)
    assert np.array_equal(sel.nearest, np.argmin(np.abs(applied[None] - ref[:, None]), axis=1))
    assert np.array_equal(sel.index[:, 0], sel.nearest) and np.all(sel.weight[:, 0] == 1)
    assert sel.period_us == pytest.approx(PAD_P, abs=1)
    # ignoring the delay would pick a frame ~8 ms (one frame) late
    wrong = select_pad_frames(ref, os_ts, 0)
    assert np.any(wrong.nearest != sel.nearest)


def test_linear_interpolation_weights():
    applied, os_ts = pad()
    ref = np.array([applied[10] + 0.25 * PAD_P])
    sel = select_pad_frames(ref, os_ts, 8000, SyncConfig(pad_mode="linear"))
    assert list(sel.index[0]) == [10, 11] and np.allclose(sel.weight[0], [0.75, 0.25], atol=1e-3)
    force = np.zeros((60, GRID_ROWS, GRID_COLS), np.float32)
    force[:, 5, 5] = np.arange(60) * 10.0
    counts, kpa = resample_pressure(force, sel, SyncConfig(pad_mode="linear"))
    assert counts[0, 5, 5] == pytest.approx(102.5, abs=0.05)
    assert kpa[0, 5, 5] == pytest.approx(102.5 * KPA_PER_COUNT, rel=1e-3)


def test_uncovered_frames_get_no_pressure():
    applied, os_ts = pad(M=20, start=50000)
    ref = np.array([0.0, 50000 + 5 * PAD_P, 1e6])
    sel = select_pad_frames(ref, os_ts, 8000)
    assert list(sel.valid) == [False, True, False] and sel.nearest[0] == -1
    force = np.ones((20, GRID_ROWS, GRID_COLS), np.float32) * 5
    counts, kpa = resample_pressure(force, sel)
    assert np.isnan(counts[0]).all() and np.isnan(kpa[2]).all() and np.all(counts[1] == 5)


def test_noise_floor_zeroes_readings_below_half_a_kpa():
    applied, os_ts = pad(M=5)
    sel = select_pad_frames(np.array([applied[2]]), os_ts, 8000)
    force = np.zeros((5, GRID_ROWS, GRID_COLS), np.float32)
    force[2, 0, 0] = 1.0  # 0.37 kPa: noise
    force[2, 0, 1] = 2.0  # 0.74 kPa: kept
    counts, kpa = resample_pressure(force, sel)
    assert counts[0, 0, 0] == 0 and counts[0, 0, 1] == 2 and counts.dtype == np.float32
    counts, _ = resample_pressure(force, sel, SyncConfig(noise_floor_kpa=0.0))
    assert counts[0, 0, 0] == 1


def test_bad_pad_streams_are_named():
    with pytest.raises(SyncError, match="pressure stream"):
        select_pad_frames(np.zeros(3), np.array([5]), 8000)
    with pytest.raises(SyncError, match="pressure stream: OS timestamps must increase"):
        select_pad_frames(np.zeros(3), np.array([5, 5, 6]), 8000)
    sel = select_pad_frames(np.zeros(1), np.array([0, 8333]), 0)
    with pytest.raises(SyncError, match="pressure stream: force must be"):
        resample_pressure(np.zeros((2, 10, 10)), sel)


def test_h5py_dataset_force(tmp_path):
    h5py = pytest.importorskip("h5py")
    applied, os_ts = pad(M=30)
    force = np.random.default_rng(0).uniform(0, 50, (30, GRID_ROWS, GRID_COLS)).astype(np.float32)
    with h5py.File(tmp_path / "p.h5", "w") as f:
        f["force"] = force
    ref = applied[[3, 3, 7, 20]] + 10
    sel = select_pad_frames(ref, os_ts, 8000)
    with h5py.File(tmp_path / "p.h5", "r") as f:
        a, _ = resample_pressure(f["force"], sel)
    b, _ = resample_pressure(force, sel)
    assert np.array_equal(a, b)


def test_the_clock_line_takes_the_arrival_jitter_out_and_keeps_dropped_frames_slots():
    rng = np.random.default_rng(3)
    applied = 1e5 + np.arange(240) * PAD_P * (1 + 20e-6)  # a pad clock 20 ppm fast of the OS clock
    keep = np.ones(240, bool)
    keep[[50, 51, 120]] = False  # dropped frames
    applied = applied[keep]
    os_ts = np.rint(applied + 8000 + np.clip(rng.normal(0, 500, len(applied)), -1500, 1500)).astype(np.int64)
    ref = applied[5:-5:3] + 0.45 * PAD_P  # frames near halfway between two pad frames
    truth = np.searchsorted(applied, ref) - 1 + (ref - applied[np.searchsorted(applied, ref) - 1] > PAD_P / 2)
    line = select_pad_frames(ref, os_ts, 8000)
    stamps = select_pad_frames(ref, os_ts, 8000, SyncConfig(pad_clock="stamps"))
    assert np.array_equal(line.nearest, truth)
    assert np.mean(stamps.nearest != truth) > 0.1  # the raw stamps pick the neighbour often
