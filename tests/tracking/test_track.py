"""egopressure.tracking.track: the head camera's pose on every timeline frame,
on synthetic IR frames at the ego IR resolution (320 x 288, fx ~ 252 px, mild
radial distortion) with realistic blob noise, hidden markers and spurious blobs."""

import numpy as np
import pytest

from egopressure.progress import RecordingProgress
from egopressure.rig.markers import default_marker_layout
from egopressure.tracking.config import InterpolationConfig, TrackingConfig
from egopressure.tracking.track import TrackStatus, track_frame, track_head
from tracking.marker_synth import EGO_IR, ego_calibration, ego_sequence, render_ir, rotation_error_deg, view_pose


@pytest.fixture(scope="module")
def sequence():
    return ego_sequence(240, seed=11)


@pytest.fixture(scope="module")
def track(sequence):
    return track_head(sequence.ir, ego_calibration(), default_marker_layout(), workers=2)


def test_acceptance_accuracy(sequence, track):
    assert track.ego_R.shape == (240, 3, 3) and track.ego_T.shape == (240, 3)
    assert track.status.dtype == np.uint8 and track.n_markers.dtype == np.int16
    ok = track.status == TrackStatus.TRACKED
    it = track.status == TrackStatus.INTERPOLATED
    assert ok.mean() > 0.85 and it.any()
    rot = rotation_error_deg(track.ego_R, sequence.R)
    trans = np.linalg.norm(track.ego_T - sequence.T, axis=1)
    assert np.mean(track.reprojection_error_px[ok]) <= 0.4
    assert np.median(rot[ok]) < 0.2 and np.median(trans[ok]) < 0.002
    assert np.median(rot[it]) < 0.4 and np.median(trans[it]) < 0.004  # within 2x on interpolated frames
    assert np.all(track.n_markers[ok] >= 4) and np.all(track.reprojection_error_px[ok] <= 1.0)


def test_frames_with_every_marker_hidden_are_interpolated(sequence, track):
    blank = sequence.blanked
    assert blank.any()
    inner = blank.copy()
    inner[[0, -1]] = False
    assert np.all(track.status[inner] != TrackStatus.TRACKED)
    assert np.all(track.n_markers[blank] == 0)
    assert sum(track.rejections.values()) == int((track.status != TrackStatus.TRACKED).sum())


def test_frame_index_selects_frames_and_missing_frames_are_filled(sequence):
    fi = np.arange(0, 60)
    fi[[10, 11, 30]] = -1  # the camera dropped these timeline frames
    tr = track_head(sequence.ir, ego_calibration(), default_marker_layout(), frame_index=fi)
    assert len(tr.status) == 60 and np.array_equal(tr.frame_index, fi)
    assert np.all(tr.status[[10, 11, 30]] == TrackStatus.INTERPOLATED)
    assert tr.rejections.get("no IR frame") == 3
    rot = rotation_error_deg(tr.ego_R[[10, 11, 30]], sequence.R[[10, 11, 30]])
    assert np.all(rot < 0.5)


def test_no_extrapolation_beyond_tracked_frames():
    lay, calib = default_marker_layout(), ego_calibration()
    seq = ego_sequence(20, seed=3, p_hidden=0.0, p_spurious=0.0, p_blank=0.0)
    ir = seq.ir.copy()
    dark = np.full_like(ir[0], 900)
    ir[:3] = dark  # nothing visible at the start and the end
    ir[-2:] = dark
    tr = track_head(ir, calib, lay)
    assert np.all(tr.status[:3] == TrackStatus.LOST) and np.all(tr.status[-2:] == TrackStatus.LOST)
    assert np.isnan(tr.ego_R[:3]).all() and np.isnan(tr.ego_T[-2:]).all()
    assert np.all(tr.status[3:-2] == TrackStatus.TRACKED)
    # longer gaps than max_gap_frames stay lost
    ir2 = seq.ir.copy()
    ir2[5:12] = dark
    tr2 = track_head(ir2, calib, lay, cfg=TrackingConfig(interpolation=InterpolationConfig(max_gap_frames=4)))
    assert np.all(tr2.status[5:12] == TrackStatus.LOST)
    tr3 = track_head(ir2, calib, lay, cfg=TrackingConfig(interpolation=InterpolationConfig(enabled=False)))
    assert not np.any(tr3.status == TrackStatus.INTERPOLATED)


def test_fewer_than_four_markers_is_a_flagged_frame():
    lay, calib = default_marker_layout(), ego_calibration()
    rng = np.random.default_rng(0)
    R, T = view_pose(-90, 60, 0.5, 0)
    hidden = np.ones(9, bool)
    hidden[[0, 3, 5]] = False  # three markers left
    img, _ = render_ir(EGO_IR, R, T, lay, rng, True, hidden)
    est = track_frame(img, lay, calib)
    assert not est.ok and "fewer than min_markers" in est.reason and np.isnan(est.T).all()


def test_progress_and_summary(sequence):
    rec = RecordingProgress()
    tr = track_head(sequence.ir[:30], ego_calibration(), default_marker_layout(), progress=rec)
    assert rec.advances[-1] == ("frames", 30, 30)
    assert rec.series("tracked_fraction")[-1] == pytest.approx(tr.summary()["tracked_fraction"])
    s = tr.summary()
    assert s["frames"] == 30 and abs(s["tracked_fraction"] + s["interpolated_fraction"] + s["lost_fraction"] - 1) < 1e-9


def test_bad_frame_index_names_the_camera(sequence):
    with pytest.raises(ValueError, match="camera 'd'"):
        track_head(sequence.ir[:5], ego_calibration(), default_marker_layout(), frame_index=[0, 1, 9])


def test_prediction_from_the_previous_pose_gives_the_full_search_result(sequence, track):
    """Identification by the previous frame's pose (the default) labels what the full search labels:
    the same status, markers and poses on every frame; and the result does not depend on the threads."""
    search = track_head(sequence.ir, ego_calibration(), default_marker_layout(),
                        cfg=TrackingConfig.model_validate({"prediction": {"enabled": False}}), workers=1)
    np.testing.assert_array_equal(track.status, search.status)
    np.testing.assert_array_equal(track.n_markers, search.n_markers)
    ok = track.tracked
    np.testing.assert_allclose(track.ego_R[ok], search.ego_R[ok], atol=1e-9)
    np.testing.assert_allclose(track.ego_T[ok], search.ego_T[ok], atol=1e-9)
    one = track_head(sequence.ir, ego_calibration(), default_marker_layout(), workers=1)
    np.testing.assert_array_equal(one.ego_R, track.ego_R)


def test_a_wrong_previous_pose_falls_back_to_the_search(sequence):
    """A previous pose 5 cm off predicts the markers nowhere near their blobs: no predicted
    labelling, and `track_frame` still finds the frame's pose by the full search."""
    from dataclasses import replace

    from egopressure.tracking.blobs import detect_blobs
    from egopressure.tracking.track import predict_identification

    calib, layout, cfg = ego_calibration(), default_marker_layout(), TrackingConfig()
    t = int(np.flatnonzero(track_head(sequence.ir[:3], calib, layout).tracked)[0])
    good = track_frame(sequence.ir[t], layout, calib, cfg)
    assert good.ok
    blobs = detect_blobs(sequence.ir[t], cfg.blobs).centroids
    assert predict_identification(blobs, layout, calib, good, cfg) is not None
    off = replace(good, T_depth=good.T_depth + np.array([0.05, 0.0, 0.0]))
    assert predict_identification(blobs, layout, calib, off, cfg) is None
    again = track_frame(sequence.ir[t], layout, calib, cfg, previous=off)
    assert again.ok
    np.testing.assert_allclose(again.R, good.R, atol=1e-9)
