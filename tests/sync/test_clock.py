"""egopressure.sync.clock: device ticks -> OS time on the trigger grid."""

import numpy as np
import pytest

from egopressure.sync.clock import check_frame_counts, first_exposure_at_or_after, map_camera_clock
from egopressure.sync.config import SyncConfig
from egopressure.sync.signal import MarkerSwitching, SyncError

P, ORIGIN, DELAY = 33333, 1_000_000_000, 320


def camera(k, lit_k, offset=-7_777_777_777, jitter=0, seed=0):
    """Ticks of exposures k (sorted) and the switching of the lit ones."""
    rng = np.random.default_rng(seed)
    k = np.asarray(k)
    ticks = ORIGIN + k * P + DELAY + offset + rng.integers(-jitter, jitter + 1, len(k))
    lit = np.isin(k, lit_k)
    idx = np.nonzero(lit)[0]
    fd = idx[-1] + 1 if idx[-1] + 1 < len(k) else -1
    return ticks, MarkerSwitching(lit, 0.5, 10.0, int(idx[0]), int(idx[-1]), int(fd), 0)


def test_first_exposure_at_or_after():
    assert first_exposure_at_or_after(ORIGIN + 2 * P + DELAY, ORIGIN, P, DELAY) == 2
    assert first_exposure_at_or_after(ORIGIN + 2 * P + DELAY + 1, ORIGIN, P, DELAY) == 3


def test_anchor_on_switch_on_with_dropped_frames():
    k = np.r_[3:20, 22:40]  # two frames dropped mid-way
    t0 = ORIGIN + 9 * P + 1000  # exposure 10 (delay 320) is the first at/after t0
    t1 = ORIGIN + 30 * P + 5000  # exposure 31 is the first dark
    ticks, sw = camera(k, np.arange(10, 31), jitter=50)
    m = map_camera_clock(ticks, sw, t0, t1, ORIGIN, P, DELAY, "4")
    assert np.array_equal(m.exposure_index, k) and m.anchor == "switch_on"
    assert np.array_equal(m.os_timestamp_us, ORIGIN + k * P + DELAY)
    assert m.frames_between_markers == m.expected_frames_between_markers == 21
    assert m.dropped_frames == 2 and m.max_residual_us <= 100
    assert abs(m.clock_offset_us - 7_777_777_777) <= 50
    check_frame_counts({"4": m}, {"4": sw})


def test_drop_at_the_switch_on_anchors_on_the_switch_off():
    k = np.r_[3:9, 11:40]  # exposures 9 and 10 lost: the first lit frame received is 11
    t0 = ORIGIN + 9 * P + 1000  # lit from exposure 10
    t1 = ORIGIN + 30 * P + 5000
    ticks, sw = camera(k, np.arange(10, 31))
    m = map_camera_clock(ticks, sw, t0, t1, ORIGIN, P, DELAY, "2")
    assert m.anchor == "switch_off" and np.array_equal(m.exposure_index, k)
    check_frame_counts({"2": m}, {"2": sw})


def test_drops_at_both_switches_fail_naming_the_camera():
    k = np.r_[3:9, 11:30, 33:40]
    ticks, sw = camera(k, np.arange(10, 31))
    with pytest.raises(SyncError, match="camera '6': cannot anchor"):
        map_camera_clock(ticks, sw, ORIGIN + 9 * P + 1000, ORIGIN + 30 * P + 5000, ORIGIN, P, DELAY, "6")


def test_late_switch_on_makes_the_counts_disagree():
    """A camera whose first lit frame is one late (misdetected) is caught by the count check."""
    k = np.arange(3, 40)
    t0, t1 = ORIGIN + 9 * P + 1000, ORIGIN + 30 * P + 5000
    ticks, good = camera(k, np.arange(10, 31))
    _, late = camera(k, np.arange(11, 31))
    m_good = map_camera_clock(ticks, good, t0, t1, ORIGIN, P, DELAY, "1")
    m_late = map_camera_clock(ticks, late, t0, t1, ORIGIN, P, DELAY, "7")
    assert m_late.frames_between_markers == 20 != m_late.expected_frames_between_markers
    with pytest.raises(SyncError, match=r"camera\(s\) '7'.*1: 21 \(expected 21\).*7: 20 \(expected 21\)"):
        check_frame_counts({"1": m_good, "7": m_late}, {"1": good, "7": late})


def test_ticks_off_the_trigger_grid_or_not_increasing():
    k = np.arange(3, 20)
    ticks, sw = camera(k, np.arange(8, 15))
    bad = ticks.copy()
    bad[5] += P // 2 - 10
    with pytest.raises(SyncError, match="camera 'd': device tick of frame 5"):
        map_camera_clock(bad, sw, ORIGIN + 7 * P, ORIGIN + 14 * P + 500, ORIGIN, P, DELAY, "d", SyncConfig())
    bad = ticks.copy()
    bad[7] = bad[6]
    with pytest.raises(SyncError, match="camera 'd': device timestamps not increasing"):
        map_camera_clock(bad, sw, ORIGIN + 7 * P, ORIGIN + 14 * P + 500, ORIGIN, P, DELAY, "d")


def test_device_clock_drift_is_absorbed():
    """A device clock 200 ppm fast drifts by ~7 ms over 1000 frames: still every
    frame lands on its exposure, and the drift is measured."""
    k = np.r_[2:500, 503:1000]
    ticks = (ORIGIN + k * P + DELAY) * (1 + 200e-6) - 123456789
    lit = np.isin(k, np.arange(10, 990))
    idx = np.nonzero(lit)[0]
    sw = MarkerSwitching(lit, 0.5, 10.0, int(idx[0]), int(idx[-1]), int(idx[-1] + 1), 0)
    t0, t1 = ORIGIN + 9 * P + 1000, ORIGIN + 989 * P + 1000
    m = map_camera_clock(np.rint(ticks).astype(np.int64), sw, t0, t1, ORIGIN, P, DELAY, "1")
    assert np.array_equal(m.exposure_index, k) and m.dropped_frames == 3
    assert m.clock_drift_ppm == pytest.approx(200, abs=1) and m.max_residual_us < 2
