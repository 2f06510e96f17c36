"""egopressure.sync.signal: marker-light signals and where the markers switch."""

import numpy as np
import pytest

from egopressure.rig.camera import matrix_to_rt
from egopressure.rig.markers import default_marker_layout
from egopressure.sync.config import SyncConfig
from egopressure.sync.signal import (SyncError, camera_light_signal, detect_switching, marker_projections, otsu_split,
                                     read_frames, spot_signal, static_marker_signal)
from sync.sync_synth import static_calibration
from tracking.marker_synth import EGO_IR, IRScene, ego_path, render_ir
from egopressure.rig.camera import Intrinsics

DEPTH = Intrinsics(126.4, 126.4, 79.5, 71.5, 160, 144, np.array([0.03, -0.01, 0, 0, 0, 0, 0, 0]))


def static_frames(lit, hidden_rate=0.0, seed=0, token="3", scene=IRScene(flux=6e5)):
    rng = np.random.default_rng(seed)
    calib = static_calibration(token, DEPTH, rng)
    R, T = matrix_to_rt(calib.world_to_depth())
    lay = default_marker_layout()
    ir = np.stack([render_ir(DEPTH, R, T, lay, rng, bool(l), rng.random(9) < hidden_rate, 0, scene)[0]
                   for l in lit])
    return ir, calib, lay


def test_otsu_split_separates_two_levels():
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.normal(10, 1, 50), rng.normal(100, 3, 30)])
    thr, sep = otsu_split(v)
    assert 20 < thr < 85 and sep > 10
    thr, sep = otsu_split(rng.normal(10, 1, 80))
    assert sep < 3  # one level: weak separation
    assert otsu_split(np.full(10, 5.0))[1] == 0.0
    assert otsu_split(np.array([0.0, 0, 0, 7, 7]))[1] == float("inf")


def test_static_signal_tolerates_hidden_markers():
    lit = np.r_[np.zeros(6), np.ones(20), np.zeros(5)].astype(bool)
    ir, calib, lay = static_frames(lit, hidden_rate=0.4)
    uv = marker_projections(calib, lay, 2)
    assert len(uv) == 9
    s = static_marker_signal(ir, uv)
    sw = detect_switching(s, "3")
    assert np.array_equal(sw.lit, lit)
    assert (sw.first_lit, sw.last_lit, sw.first_dark, sw.occluded) == (6, 25, 26, 0)
    assert sw.separation > SyncConfig().min_separation


def test_spot_signal_of_the_moving_head_camera():
    rng = np.random.default_rng(1)
    lay = default_marker_layout()
    lit = np.r_[np.zeros(5), np.ones(15), np.zeros(4)].astype(bool)
    poses = ego_path(len(lit), rng)
    ir = np.stack([render_ir(EGO_IR, R, T, lay, rng, bool(l), rng.random(9) < 0.2)[0] for (R, T), l in zip(poses, lit)])
    s = spot_signal(ir)
    assert np.array_equal(detect_switching(s, "d").lit, lit)
    from tracking.marker_synth import ego_calibration
    assert np.allclose(camera_light_signal(ir, ego_calibration(), lay), s)  # no static pose: the spot measure


def test_never_lit_is_an_error_naming_the_camera():
    ir, calib, lay = static_frames(np.zeros(20, bool))
    s = camera_light_signal(ir, calib, lay)
    with pytest.raises(SyncError, match="camera '5': markers lit in no frame"):
        detect_switching(s, "5")
    with pytest.raises(SyncError, match="camera '5': the IR stream has no frames"):
        detect_switching(np.zeros(0), "5")


def test_stream_ending_lit_has_no_dark_frame():
    sw = detect_switching(np.r_[np.zeros(4), np.full(6, 100.0)], "2")
    assert sw.first_lit == 4 and sw.first_dark == -1


def test_occlusion_inside_the_lit_run_is_counted():
    sig = np.r_[np.zeros(3), np.full(4, 100.0), 0.0, np.full(3, 100.0), np.zeros(3)]
    sw = detect_switching(sig, "d")
    assert (sw.first_lit, sw.last_lit, sw.first_dark, sw.occluded) == (3, 10, 11, 1)


class LazyFrames:
    """An IR source without slicing (e.g. a directory of PNGs)."""

    def __init__(self, a):
        self.a = a

    def __len__(self):
        return len(self.a)

    def __getitem__(self, i):
        if not isinstance(i, (int, np.integer)):
            raise TypeError("integer index only")
        return self.a[i]


def test_lazy_sources_give_the_same_signal():
    ir, calib, lay = static_frames(np.r_[np.zeros(3), np.ones(5)].astype(bool))
    assert read_frames(LazyFrames(ir), 2, 5).shape == (3, *ir.shape[1:])
    assert np.allclose(camera_light_signal(LazyFrames(ir), calib, lay), camera_light_signal(ir, calib, lay))
