import numpy as np
import pytest

from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.rig.timing import RigTiming
from egopressure.synth.clocks import make_sequence_clock


@pytest.fixture(scope="module")
def clock():
    return make_sequence_clock(np.random.default_rng(4), RigTiming(), 60, 1_700_000_000_000_000, drop_prob=0.05)


def test_start_drops_and_later_gaps(clock):
    P = clock.trigger_period_us
    for t in CAMERA_TOKENS:
        cam = clock.cameras[t]
        assert cam.n_dropped_start in (1, 2, 3)  # the simulator drops 1-3 frames at each start
        assert cam.trigger_index[0] == cam.n_dropped_start
        expected = np.setdiff1d(np.arange(cam.n_dropped_start, 60), cam.dropped)
        assert np.array_equal(cam.trigger_index, expected)
        steps = np.rint(np.diff(cam.device_timestamp_us) / P).astype(int)
        assert np.array_equal(steps, np.diff(cam.trigger_index))
        delay = RigTiming().exposure_delay_us[t]
        assert np.array_equal(cam.os_exposure_us, clock.trigger_origin_us + cam.trigger_index * P + delay)
        assert abs(cam.device_offset_us) > 10**5
    assert sum(len(c.dropped) for c in clock.cameras.values()) > 0


def test_marker_switching_follows_the_next_pulse(clock):
    log, P, o = clock.marker_log, clock.trigger_period_us, clock.trigger_origin_us
    assert log.trigger_origin_us == o and log.trigger_period_us == P
    assert clock.marker_on_index == int(np.ceil((log.t0_us - o) / P))
    assert clock.marker_off_index == int(np.ceil((log.t1_us - o) / P))
    assert 250_000 < log.t0_us - o < 350_000
    for t_us in (log.t0_us, log.t1_us):
        phase = (t_us - o) % P
        assert 2000 <= phase <= P - 2000  # never ambiguous w.r.t. any exposure delay
    assert clock.marker_off_index < clock.n_triggers
    for t in CAMERA_TOKENS:  # no camera dropped the frames around the switch
        d = set(clock.cameras[t].dropped.tolist())
        assert not d & {clock.marker_on_index - 1, clock.marker_on_index, clock.marker_off_index - 1,
                        clock.marker_off_index}
    lit = clock.marker_lit(np.arange(clock.n_triggers))
    assert lit.sum() == clock.marker_off_index - clock.marker_on_index


def test_pad_clock_and_delay(clock):
    d = np.diff(clock.pad_os_us)
    assert np.all((d >= 8333) & (d <= 8334))
    assert np.array_equal(clock.pad_os_us - clock.pad_pressure_time_us, np.full(len(d) + 1, 8000))
    assert clock.pad_os_us[0] < clock.trigger_origin_us and clock.pad_os_us[-1] > clock.trigger_os_us[-1] + 8000
    j = clock.pad_frame_of_trigger()
    target = clock.trigger_os_us + 8000
    err = np.abs(clock.pad_os_us[j] - target)
    assert err.max() <= 4167
    assert np.all(err <= np.abs(clock.pad_os_us[np.clip(j + 1, 0, None)] - target))
    assert np.all(err <= np.abs(clock.pad_os_us[j - 1] - target))


def test_too_short_sequence_is_rejected():
    with pytest.raises(ValueError, match="frames_per_sequence"):
        make_sequence_clock(np.random.default_rng(0), RigTiming(), 12, 0, marker_on_ms=300)
