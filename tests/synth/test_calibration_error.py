"""Calibration and clock errors of the rig simulator: the written rig files
are a realistic calibration of the rendering cameras, the recorded
timestamps carry drift and jitter, the ground truth stays exact, and the real
sync stage still aligns every frame."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from pydantic import ValidationError

from egopressure.io.raw import read_raw_session
from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN, STATIC_TOKENS, RigCalibration, project_points
from egopressure.rig.markers import default_marker_layout
from egopressure.rig.timing import RigTiming
from egopressure.synth.calibration_error import (
    CalibrationErrorConfig, calibration_reprojection_rms_px, load_rendering_rig, marker_registration_rms_mm,
    nominal_head_pose, perturb_pose, reprojection_errors_px, workspace_points, written_rig,
)
from egopressure.synth.clocks import PAD_CLOCK, ClockErrorConfig, ClockErrors, draw_clock_drifts, make_sequence_clock
from egopressure.synth.config import SimConfig, sim_preset
from egopressure.synth.groundtruth import groundtruth_dir, load_groundtruth
from egopressure.synth.rig import make_rig_calibration

ZERO_CAL = {k: 0.0 for k in CalibrationErrorConfig.model_fields}
ZERO_CLOCK = {k: 0.0 for k in ClockErrorConfig.model_fields}
SEQ = "p_001_index_press_high_right"


def _calibrations_equal(a: RigCalibration, b: RigCalibration) -> bool:
    for t in CAMERA_TOKENS:
        x, y = a[t], b[t]
        if x.color != y.color or x.depth != y.depth or not np.array_equal(x.depth_to_color, y.depth_to_color):
            return False
        if (x.world_to_color is None) != (y.world_to_color is None):
            return False
        if x.world_to_color is not None and not np.array_equal(x.world_to_color, y.world_to_color):
            return False
    return True


# -- the calibration error itself ----------------------------------------------------------------


def test_default_error_reprojects_a_few_tenths_of_a_pixel_at_the_default_resolution():
    cfg = SimConfig()
    assert cfg.color_scale == 0.25  # the default colour resolution: 640 x 360 static
    rms, markers = [], []
    for seed in range(10):
        rendering = make_rig_calibration(seed, cfg.color_scale, cfg.depth_scale, cfg.distortion)
        written, layout = written_rig(rendering, default_marker_layout(), cfg.calibration_error, seed)
        rms.append(calibration_reprojection_rms_px(rendering, written))
        markers.append(marker_registration_rms_mm(default_marker_layout(), layout))
        if seed == cfg.seed:
            assert 0.3 <= rms[-1] <= 0.5, rms[-1]
            ego = calibration_reprojection_rms_px(rendering, written, tokens=(EGO_TOKEN,),
                                                  poses={EGO_TOKEN: nominal_head_pose()})
            assert 0.0 < ego < 0.5  # the head-mounted camera's intrinsics are off too
    pooled = float(np.sqrt(np.mean(np.square(rms))))
    assert 0.33 <= pooled <= 0.47, rms
    assert max(rms) < 0.6 and min(rms) > 0.2
    # pad registration: about a millimetre
    assert 0.7 <= float(np.sqrt(np.mean(np.square(markers)))) <= 1.5, markers
    assert max(markers) < 3.0


def test_error_scales_with_the_configured_magnitude_and_is_seeded():
    rendering = make_rig_calibration(3)
    base = CalibrationErrorConfig()
    doubled = CalibrationErrorConfig(**{k: 2 * v for k, v in base.model_dump().items()})
    w1, m1 = written_rig(rendering, default_marker_layout(), base, 3)
    w2, m2 = written_rig(rendering, default_marker_layout(), doubled, 3)
    r1, r2 = calibration_reprojection_rms_px(rendering, w1), calibration_reprojection_rms_px(rendering, w2)
    assert r2 == pytest.approx(2 * r1, rel=0.02)  # the same draws, twice the size (first order)
    d = default_marker_layout()
    assert marker_registration_rms_mm(d, m2) == pytest.approx(2 * marker_registration_rms_mm(d, m1), rel=0.02)
    again, m_again = written_rig(rendering, default_marker_layout(), base, 3)
    assert _calibrations_equal(again, w1) and m_again == m1
    other, _ = written_rig(rendering, default_marker_layout(), base, 4)
    assert not _calibrations_equal(other, w1)
    # only the colour cameras change: the depth sensors and DepthToColor are the factory calibration
    for t in CAMERA_TOKENS:
        assert w1[t].depth == rendering[t].depth and np.array_equal(w1[t].depth_to_color, rendering[t].depth_to_color)
        assert w1[t].color != rendering[t].color
    assert w1[EGO_TOKEN].world_to_color is None


def test_rotation_error_turns_the_camera_about_its_centre():
    cam = make_rig_calibration(0)["2"]
    cfg = CalibrationErrorConfig(**{**ZERO_CAL, "rotation_deg": 0.5})
    M = perturb_pose(cam.world_to_color, cfg, np.random.default_rng(1))
    C = -M[:3, :3].T @ M[:3, 3]
    np.testing.assert_allclose(C, cam.center, atol=1e-12)
    angle = np.degrees(np.arccos(np.clip((np.trace(M[:3, :3] @ cam.R.T) - 1) / 2, -1, 1)))
    assert 0.05 < angle < 2.5
    cfg = CalibrationErrorConfig(**{**ZERO_CAL, "translation_mm": 2.0})
    M = perturb_pose(cam.world_to_color, cfg, np.random.default_rng(1))
    np.testing.assert_array_equal(M[:3, :3], cam.R)
    assert 0.3 < 1000 * np.linalg.norm(-M[:3, :3].T @ M[:3, 3] - cam.center) < 8


def test_zero_error_returns_the_rendering_rig_and_measures_zero():
    rendering = make_rig_calibration(0)
    zero = CalibrationErrorConfig(**ZERO_CAL)
    assert zero.is_zero and not CalibrationErrorConfig().is_zero
    written, layout = written_rig(rendering, default_marker_layout(), zero, 0)
    assert written is rendering and layout == default_marker_layout()
    assert calibration_reprojection_rms_px(rendering, written) == 0.0
    errs = reprojection_errors_px(rendering, written, workspace_points())
    assert all(len(e) > 100 for e in errs.values())  # every static camera sees the workspace


def test_measuring_needs_a_pose_for_the_head_camera_and_equal_sizes():
    rendering = make_rig_calibration(0)
    with pytest.raises(ValueError, match="camera 'd' has no static pose"):
        calibration_reprojection_rms_px(rendering, rendering, tokens=(EGO_TOKEN,))
    smaller = make_rig_calibration(0, color_scale=0.125)
    with pytest.raises(ValueError, match="camera '1': image sizes differ"):
        calibration_reprojection_rms_px(rendering, smaller)
    with pytest.raises(ValueError, match="n_xy >= 2"):
        workspace_points(1)


def test_bad_settings_name_the_field():
    with pytest.raises(ValidationError, match="calibration_error.rotation_deg"):
        SimConfig.model_validate({"calibration_error": {"rotation_deg": -1}})
    with pytest.raises(ValidationError, match="calibration_error.principle_point_px"):
        SimConfig.model_validate({"calibration_error": {"principle_point_px": 1}})
    with pytest.raises(ValidationError, match="clock_error.pad_jitter_us"):
        SimConfig.model_validate({"clock_error": {"pad_jitter_us": 5000}})
    cfg = sim_preset("tiny", calibration_error={"translation_mm": 1.0})
    assert cfg.calibration_error.translation_mm == 1.0 and cfg.calibration_error.rotation_deg == 0.025


# -- clocks ----------------------------------------------------------------------------------------


def _long_clock(errors: ClockErrors | None):
    return make_sequence_clock(np.random.default_rng(4), RigTiming(), 3000, 1_700_000_000_000_000, drop_prob=0.01,
                               errors=errors)


def test_drift_and_jitter_appear_in_the_written_timestamps_with_the_configured_magnitude():
    cfg = ClockErrorConfig()
    drifts = draw_clock_drifts(cfg, np.random.default_rng(9))
    assert all(abs(drifts[t]) <= cfg.camera_drift_ppm for t in CAMERA_TOKENS)
    assert abs(drifts[PAD_CLOCK]) <= cfg.pad_drift_ppm and len(set(drifts.values())) == 9
    errors = ClockErrors(drifts, cfg.camera_jitter_us, cfg.pad_jitter_us, np.random.default_rng(10))
    clock, exact = _long_clock(errors), _long_clock(None)
    for t in CAMERA_TOKENS:
        cam, ref = clock.cameras[t], exact.cameras[t]
        # the ground truth is the same exact trigger grid with or without errors
        assert np.array_equal(cam.trigger_index, ref.trigger_index)
        delay = RigTiming().exposure_delay_us[t]
        assert np.array_equal(cam.os_exposure_us, clock.trigger_origin_us + cam.trigger_index * 33333 + delay)
        assert cam.drift_ppm == drifts[t]
        elapsed = (cam.os_exposure_us - clock.trigger_origin_us).astype(np.float64)
        dev = (cam.device_timestamp_us - cam.device_offset_us).astype(np.float64)
        slope, icpt = np.polyfit(elapsed, dev, 1)
        assert (slope - 1) * 1e6 == pytest.approx(drifts[t], abs=1.0)  # ppm
        assert (dev - (slope * elapsed + icpt)).std() == pytest.approx(cfg.camera_jitter_us, rel=0.1)
        jitter = dev - elapsed - np.rint(elapsed * drifts[t] * 1e-6)  # what is left after the true drift
        assert jitter.std() == pytest.approx(cfg.camera_jitter_us, rel=0.1)
        assert np.abs(jitter).max() <= 3 * cfg.camera_jitter_us
    # the pad: its stamps jitter around the exact arrival times; the sample clock drifts
    jit = (clock.pad_recorded_us - clock.pad_os_us).astype(np.float64)
    assert jit.std() == pytest.approx(cfg.pad_jitter_us, rel=0.1) and np.abs(jit).max() <= 3 * cfg.pad_jitter_us + 1
    assert np.all(np.diff(clock.pad_recorded_us) > 0)
    period = np.polyfit(np.arange(len(clock.pad_os_us)), clock.pad_os_us.astype(np.float64), 1)[0]
    assert (1e6 / 120 / period - 1) * 1e6 == pytest.approx(drifts[PAD_CLOCK], abs=0.5)
    assert np.array_equal(clock.pad_os_us - clock.pad_pressure_time_us, np.full(len(clock.pad_os_us), 8000))


def test_zero_clock_error_stamps_the_exact_times():
    errors = ClockErrors.none()
    clock = _long_clock(errors)
    for t in CAMERA_TOKENS:
        cam = clock.cameras[t]
        assert np.array_equal(cam.device_timestamp_us - cam.device_offset_us, cam.os_exposure_us - clock.trigger_origin_us)
    assert clock.pad_stamp_us is None and clock.pad_recorded_us is clock.pad_os_us
    with pytest.raises(ValueError, match=r"drift_ppm has no entry for \['pad'\]"):
        _long_clock(ClockErrors({t: 0.0 for t in CAMERA_TOKENS}, 0.0, 0.0))


# -- sessions (marked slow: each fixture simulates a small session) --------------------------------------


@pytest.fixture(scope="module")
def zero_error_session(tmp_path_factory):
    from egopressure.synth.session import simulate_session

    cfg = sim_preset("tiny", calibration=False, frames_per_sequence=13, calibration_error=ZERO_CAL,
                     clock_error=ZERO_CLOCK)
    return simulate_session(tmp_path_factory.mktemp("zero_err") / "session", cfg), cfg


@pytest.fixture(scope="module")
def default_error_session(tmp_path_factory):
    """The tiny preset with the default calibration and clock errors, a few more frames for the timeline."""
    from egopressure.synth.session import simulate_session

    cfg = sim_preset("tiny", calibration=False, frames_per_sequence=24)
    assert cfg.calibration_error == CalibrationErrorConfig() and cfg.clock_error == ClockErrorConfig()
    return simulate_session(tmp_path_factory.mktemp("default_err") / "session", cfg), cfg


@pytest.mark.slow  # simulates a session (~5-15 s each on 2 shared cores)
def test_zero_error_session_writes_exactly_the_rendering_cameras(zero_error_session):
    session, cfg = zero_error_session
    rendering = make_rig_calibration(cfg.seed, cfg.color_scale, cfg.depth_scale, cfg.distortion)
    written = json.loads((session / "rig" / "calibration.json").read_text())["camera_calibrations"]
    assert written == rendering.to_release_json()
    for t in CAMERA_TOKENS:
        k4a = json.loads((session / "rig" / "k4a" / f"cam-{t}.k4a_calibration.json").read_text())
        assert k4a == rendering[t].to_k4a_json()
    assert json.loads((session / "rig" / "markers.json").read_text()) == default_marker_layout().to_json()
    rig = load_rendering_rig(session)
    assert _calibrations_equal(rig.calibration, rendering)
    assert rig.written_errors["static_reprojection_rms_px"] == 0.0 and rig.written_errors["marker_rms_mm"] == 0.0
    raw = read_raw_session(session)
    gt = load_groundtruth(session, SEQ)
    seq = raw.sequences[SEQ]
    for t in CAMERA_TOKENS:
        g = gt.cameras[t]
        assert np.array_equal(seq.cameras[t].device_timestamp_us - g.device_offset_us,
                              g.os_exposure_us - gt.attrs["trigger_origin_us"])
    assert np.array_equal(seq.pressure_timestamp_us - gt.pressure["pad_pressure_time_us"],
                          np.full(len(seq.pressure_timestamp_us), 8000))


@pytest.mark.slow  # simulates a session (~5-15 s each on 2 shared cores)
def test_default_error_session_writes_the_error_and_the_groundtruth_keeps_the_rendering_rig(default_error_session):
    session, cfg = default_error_session
    rendering = make_rig_calibration(cfg.seed, cfg.color_scale, cfg.depth_scale, cfg.distortion)
    rig = load_rendering_rig(session)
    assert _calibrations_equal(rig.calibration, rendering)  # exact float64 values
    assert rig.markers == default_marker_layout()
    raw = read_raw_session(session)
    expected_written, expected_markers = written_rig(rendering, default_marker_layout(), cfg.calibration_error,
                                                     cfg.seed)
    assert raw.calibration[EGO_TOKEN].color != rendering[EGO_TOKEN].color
    rms = calibration_reprojection_rms_px(rendering, raw.calibration)
    assert rms == pytest.approx(calibration_reprojection_rms_px(rendering, expected_written), rel=1e-6)
    assert rms == pytest.approx(rig.written_errors["static_reprojection_rms_px"], rel=1e-6)
    # tiny renders at half the default colour scale: half the pixel error
    assert 0.15 <= rms <= 0.25
    assert np.allclose(raw.markers.positions, expected_markers.positions, atol=1e-12)
    assert 0.2 < marker_registration_rms_mm(default_marker_layout(), raw.markers) < 3.0
    # The ground truth is in the rendering cameras: the IR markers it records are drawn where the
    # rendering rig projects the true markers, not where the written rig does.
    gt = load_groundtruth(session, SEQ)
    pos = default_marker_layout().positions
    for t in STATIC_TOKENS:
        g = gt.cameras[t]
        r = int(np.flatnonzero(g.markers_visible.any(axis=1))[0])
        vis = g.markers_visible[r]
        for calib, close in ((rendering, True), (raw.calibration, False)):
            M = calib[t].world_to_depth()
            uv = project_points(pos, M[:3, :3], M[:3, 3], calib[t].depth)
            err = np.abs(uv[vis] - g.markers_uv[r][vis]).max()
            assert (err < 1e-3) if close else (err > 1e-3), (t, close, err)
    # one drift per device and session, recorded in the ground truth
    with h5py.File(groundtruth_dir(session) / f"{SEQ}.h5", "r") as f:
        drift = {t: float(f["cameras"][t].attrs["clock_drift_ppm"]) for t in CAMERA_TOKENS}
        pad_drift = float(f.attrs["pad_clock_drift_ppm"])
    from egopressure.synth.session import session_clock_drifts

    expected = session_clock_drifts(cfg)
    assert drift == {t: expected[t] for t in CAMERA_TOKENS} and pad_drift == expected[PAD_CLOCK]
    seq = raw.sequences[SEQ]
    jitter = seq.pressure_timestamp_us - 8000 - gt.pressure["pad_pressure_time_us"]
    assert 0 < np.abs(jitter).max() <= 3 * cfg.clock_error.pad_jitter_us + 1
    for t in CAMERA_TOKENS:
        g = gt.cameras[t]
        elapsed = g.os_exposure_us - gt.attrs["trigger_origin_us"]
        resid = seq.cameras[t].device_timestamp_us - g.device_offset_us - elapsed
        assert 0 < np.abs(resid).max() <= 3 * cfg.clock_error.camera_jitter_us + 2 + 1e-6 * abs(drift[t]) * elapsed.max()


@pytest.mark.slow  # simulates a session (~5-15 s each on 2 shared cores)
def test_real_sync_stage_recovers_the_frame_alignment_with_the_default_errors(default_error_session, tmp_path):
    from egopressure.io.ingest import IngestConfig
    from egopressure.io.store import Workspace, sequence_id
    from egopressure.stages.ingest import raw_ref, run_ingest
    from egopressure.stages.sync import run_sync
    from egopressure.sync.config import SyncConfig

    session, cfg = default_error_session
    raw = read_raw_session(session)
    store = Workspace(tmp_path / "ws").sequence(sequence_id(raw.session_id, SEQ))
    ing = run_ingest(store, raw_ref(raw, SEQ), IngestConfig(), raw)
    res = run_sync(store, ing.ref, SyncConfig())
    gt = load_groundtruth(session, SEQ)
    with h5py.File(res.ref.path, "r") as f:
        k = f["timeline/trigger_index"][()]
        os_us = f["timeline/os_timestamp_us"][()]
        frames = f["timeline/camera_frame"][()]
        pad = f["pressure/pad_frame"][()]
    assert len(k) >= 10
    assert np.array_equal(gt.timeline["os_time_us"][k], os_us)  # the OS timeline is the exact one
    for c, t in enumerate(CAMERA_TOKENS):
        g = gt.cameras[t]
        truth = np.array([-1 if (r := g.row_of_trigger(int(kk))) is None else r for kk in k])
        assert np.array_equal(frames[:, c], truth), t  # every camera frame on its true pulse
    # Pressure: the pad grids 120 Hz = 4 x 30 Hz sit at a fixed phase to the trigger, so with jittered
    # stamps sync may pick the neighbour of the truly nearest grid when both are ~half a period away;
    # the grid it picks was applied within half a pad period plus the largest jitter of the pulse.
    applied = gt.pressure["pad_pressure_time_us"]
    assert np.all(pad[:, 0] >= 0)
    err = np.abs(applied[pad[:, 0]] - os_us)
    assert err.max() <= 1e6 / 120 / 2 + 3 * cfg.clock_error.pad_jitter_us
    true_nearest = gt.timeline["pad_frame"][k]
    margin = np.abs(np.abs(applied[true_nearest] - os_us) - 1e6 / 120 / 2)
    clear = margin > 3 * cfg.clock_error.pad_jitter_us + 1  # no stamp jitter can swap the two candidates
    assert np.array_equal(pad[clear, 0], true_nearest[clear])
