"""egopressure.sync.synchronize: the whole stage on a synthetic recording: eight
cameras with random clock offsets, 1-3 missing start frames and occasional
drops, markers hidden by the hand in some views, a 120 Hz pad with 8 ms delay."""

import dataclasses

import numpy as np
import pytest

from egopressure.progress import RecordingProgress
from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.rig.pad import KPA_PER_COUNT
from egopressure.sync import SyncConfig, SyncError, synchronize
from sync.sync_synth import PERIOD_US, make_session, true_pad_frame


def assert_aligned(session, result):
    """Every frame's OS time is the true one; every timeline cell holds the
    camera's true frame for that pulse (or -1 exactly where it has none)."""
    for c, tok in enumerate(CAMERA_TOKENS):
        assert np.array_equal(result.frame_timestamps_us[tok], session.true_os_us(tok)), tok
        col = result.camera_frame[:, c]
        has = col >= 0
        assert np.array_equal(session.true_exposure_index[tok][col[has]], result.trigger_index[has]), tok
        assert np.array_equal(~has, ~np.isin(result.trigger_index, session.true_exposure_index[tok])), tok
    assert np.array_equal(result.pad_frame[:, 0], true_pad_frame(session, result.timestamps_us))


@pytest.fixture(scope="module")
def session():
    return make_session(n_lit=45, seed=21)


@pytest.fixture(scope="module")
def result(session):
    return synchronize(session.cameras, session.pad, session.log, session.layout, workers=2)


def test_acceptance_zero_misaligned_frames(session, result):
    assert_aligned(session, result)
    T = len(result)
    assert T == 45 and result.camera_frame.shape == (T, 8) and result.camera_frame.dtype == np.int64
    assert np.all(np.diff(result.timestamps_us) == PERIOD_US)
    assert result.timestamps_us[0] >= session.log.t0_us and result.timestamps_us[-1] < session.log.t1_us
    delays = np.array([session.exposure_delay_us[t] for t in CAMERA_TOKENS])
    assert np.array_equal(result.camera_timestamps_us, result.timestamps_us[:, None] + delays[None])


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_offsets_and_start_drops(seed):
    s = make_session(n_lit=30, seed=seed, before=8, after=5, drop_rate=0.05)
    starts = {t: int(s.true_exposure_index[t][0]) for t in CAMERA_TOKENS}
    assert len(set(starts.values())) > 1  # cameras really start at different exposures
    r = synchronize(s.cameras, s.pad, s.log, s.layout)
    assert_aligned(s, r)
    for rep in r.report.cameras:
        assert rep.frames_between_markers == rep.expected_frames_between_markers == 30
        assert rep.clock_offset_us == pytest.approx(-s.clock_offset_us[rep.token], abs=60)
        assert rep.anchor == "switch_on"
    assert r.report.max_tick_residual_us <= 80


def test_pressure_is_the_true_pad_frame_with_the_noise_floor(session, result):
    want = true_pad_frame(session, result.timestamps_us)
    assert np.array_equal(result.pressure_counts[:, 45, 70], 10.0 + want)  # the frame id written in the patch
    assert np.all(result.pressure_counts[:, 0:3, 0:3] == 0)  # 1 count < 0.5 kPa: zeroed
    assert result.pressure_counts.dtype == result.pressure_kpa.dtype == np.float32
    assert np.allclose(result.pressure_kpa, result.pressure_counts * KPA_PER_COUNT, rtol=1e-6)
    assert result.report.pad_max_time_error_us <= 1e6 / 240 + 1
    assert result.report.frames_without_pressure == 0


def test_report(session, result):
    rep = result.report
    assert [c.token for c in rep.cameras] == list(CAMERA_TOKENS)
    for c in rep.cameras:
        assert c.first_lit_frame >= 0 and c.first_dark_frame > c.first_lit_frame
        assert c.dropped_frames == int(np.sum(np.diff(session.true_exposure_index[c.token]) - 1))
        assert c.light_separation >= SyncConfig().min_separation
    d = rep.to_json()
    assert set(d["cameras"]) == set(CAMERA_TOKENS) and d["timeline"] == "markers"
    assert rep.camera("3").token == "3"


def test_drop_at_the_switch_on_anchors_on_the_switch_off():
    # camera 4 loses the exposure at which the markers switch on (k_rec 5 + before 8)
    s = make_session(n_lit=20, seed=5, before=8, after=5, drop_rate=0.0, extra_drops={"4": [8]})
    assert 13 not in s.true_exposure_index["4"] and 12 in s.true_exposure_index["4"]
    r = synchronize(s.cameras, s.pad, s.log, s.layout)
    assert_aligned(s, r)
    assert r.report.camera("4").anchor == "switch_off"
    assert r.report.camera("3").anchor == "switch_on"


def test_switch_on_inside_the_exposure_delay_window():
    """t0 between a pulse and the static cameras' delayed exposures: those see
    the markers one pulse earlier than the head camera; still all aligned."""
    s = make_session(n_lit=15, seed=6, before=6, after=4, drop_rate=0.0, t0_phase_us=500)
    r = synchronize(s.cameras, s.pad, s.log, s.layout)
    assert_aligned(s, r)
    counts = {c.token: c.frames_between_markers for c in r.report.cameras}
    assert counts["d"] != counts["7"]  # legitimately different, as the log predicts


def test_common_timeline_and_linear_pressure(session):
    cfg = SyncConfig(timeline="common", pad_mode="linear")
    r = synchronize(session.cameras, session.pad, session.log, session.layout, cfg)
    assert_aligned(session, r)
    assert r.trigger_index[0] == max(int(session.true_exposure_index[t][0]) for t in CAMERA_TOKENS)
    assert r.trigger_index[-1] == min(int(session.true_exposure_index[t][-1]) for t in CAMERA_TOKENS)
    assert np.allclose(r.pad_weight.sum(axis=1), 1) and np.all(r.pad_frame[:, 1] == r.pad_frame[:, 0] + 1)


def test_precomputed_signals_and_progress(session, result):
    from egopressure.sync import camera_light_signal

    sig = {t: camera_light_signal(session.cameras[t].ir, session.cameras[t].calibration, session.layout)
           for t in CAMERA_TOKENS}
    rec = RecordingProgress()
    r = synchronize(session.cameras, session.pad, session.log, session.layout, signals=sig, progress=rec)
    assert np.array_equal(r.camera_frame, result.camera_frame)
    assert rec.series("timeline_frames") == [len(r)]


# -- bad input ----------------------------------------------------------------------


def test_markers_never_lit():
    s = make_session(n_lit=10, seed=7, before=5, after=3, lit_in={t: False for t in CAMERA_TOKENS})
    with pytest.raises(SyncError, match="markers never lit"):
        synchronize(s.cameras, s.pad, s.log, s.layout)


def test_markers_lit_in_no_frame_of_one_camera():
    s = make_session(n_lit=10, seed=8, before=5, after=3, lit_in={"4": False})
    with pytest.raises(SyncError, match="camera '4': markers lit in no frame") as e:
        synchronize(s.cameras, s.pad, s.log, s.layout)
    assert "camera '3'" not in str(e.value)


def test_frame_counts_disagreeing(session):
    """Camera 5 misses its first lit frame (e.g. a glitch): its switch-on is one
    exposure late and the counts no longer match the log."""
    cams = dict(session.cameras)
    s5 = cams["5"]
    sig_first = int(np.nonzero(session.true_os_us("5") >= session.log.t0_us)[0][0])
    ir = s5.ir.copy()
    ir[sig_first] = ir[0]  # a dark frame in place of the first lit one
    cams["5"] = dataclasses.replace(s5, ir=ir)
    with pytest.raises(SyncError, match=r"disagree in camera\(s\) '5'; per camera: d: 45 \(expected 45\).*5: 44"):
        synchronize(cams, session.pad, session.log, session.layout)


def test_ir_stream_missing(session):
    cams = dict(session.cameras)
    cams["2"] = dataclasses.replace(cams["2"], ir=None)
    with pytest.raises(SyncError, match="camera '2': IR stream missing"):
        synchronize(cams, session.pad, session.log, session.layout)
    cams = {t: s for t, s in session.cameras.items() if t != "6"}
    with pytest.raises(SyncError, match="camera '6': stream missing"):
        synchronize(cams, session.pad, session.log, session.layout)
    cams = dict(session.cameras)
    cams["d"] = dataclasses.replace(cams["d"], ir=cams["d"].ir[:-1])
    with pytest.raises(SyncError, match="camera 'd': .* IR frames but .* device timestamps"):
        synchronize(cams, session.pad, session.log, session.layout)


def test_bad_marker_log(session):
    log = dataclasses.replace(session.log, t1_us=session.log.t0_us - 1)
    with pytest.raises(SyncError, match="marker log"):
        synchronize(session.cameras, session.pad, log, session.layout)


def test_report_json_is_strict(result):
    from egopressure.configbase import canonical_json

    assert canonical_json(result.report.to_json())  # no NaN / inf
