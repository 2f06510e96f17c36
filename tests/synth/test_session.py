"""Acceptance tests of `simulate_session` on small generated sessions."""

import hashlib

import cv2
import numpy as np
import pytest
import trimesh

from egopressure.io.raw import read_raw_session
from egopressure.rig.camera import CAMERA_TOKENS, STATIC_TOKENS, project_points
from egopressure.rig.pad import NOISE_FLOOR_KPA, counts_to_kpa, kpa_to_counts
from egopressure.synth.calibration_error import load_rendering_rig
from egopressure.synth.groundtruth import groundtruth_dir, load_groundtruth
from egopressure.synth.session import simulate_session

PRESS = "p_001_index_press_high_right"
CALIB = "p_001_calibration_routine_right"


@pytest.fixture(scope="module")
def raw(tiny_session):
    return read_raw_session(tiny_session)


@pytest.fixture(scope="module")
def gt_press(tiny_session):
    return load_groundtruth(tiny_session, PRESS)


def test_session_validates_with_the_expected_sequences(raw, tiny_session):
    assert list(raw.sequences) == [CALIB, PRESS]
    cal, press = raw.sequences[CALIB].meta, raw.sequences[PRESS].meta
    assert cal.is_calibration and cal.gesture == "calibration_routine" and cal.hand_side == "right"
    assert not press.is_calibration and press.gesture == "index_press_high"
    assert press.participant["id"] == "p_001" and press.participant["sequence_name"] == PRESS
    assert raw.rig_name == "egopressure-synthetic"
    assert len(raw.markers) == 9
    assert not any(p.suffix == ".h5" for p in tiny_session.rglob("*"))  # ground truth lives beside it
    assert groundtruth_dir(tiny_session).is_dir()


def test_same_seed_gives_identical_bytes_whatever_the_workers(tiny_session, tiny_session_pool):
    def digest(root):
        return {p.relative_to(root).as_posix(): hashlib.blake2b(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    a, b = digest(tiny_session), digest(tiny_session_pool)
    assert len(a) > 500 and a == b
    assert digest(groundtruth_dir(tiny_session)) == digest(groundtruth_dir(tiny_session_pool))


def test_refuses_to_overwrite(tiny_session):
    with pytest.raises(FileExistsError, match="not empty"):
        simulate_session(tiny_session)


def test_dropped_start_frames_are_really_missing(raw, tiny_session):
    for name, seq in raw.sequences.items():
        gt = load_groundtruth(tiny_session, name)
        P = raw.timing.trigger_period_us
        for t in CAMERA_TOKENS:
            cam, g = seq.cameras[t], gt.cameras[t]
            assert len(g.trigger_index) == cam.n_frames
            assert g.n_dropped_start in (1, 2, 3) and g.trigger_index[0] == g.n_dropped_start
            steps = np.rint(np.diff(cam.device_timestamp_us) / P).astype(int)
            assert np.array_equal(steps, np.diff(g.trigger_index))  # gaps = dropped exposures
            # From the raw data alone: anchor on the first lit exposure (IR markers saturated).
            lit = [cv2.imread(str(cam.path("ir", r)), cv2.IMREAD_UNCHANGED).max() >= 65535
                   for r in range(cam.n_frames)]
            r_on = int(np.argmax(lit))
            log = seq.marker_log
            k_on = int(np.ceil((log.t0_us - log.trigger_origin_us) / log.trigger_period_us))
            k = k_on + np.rint((cam.device_timestamp_us - cam.device_timestamp_us[r_on]) / P).astype(int)
            assert np.array_equal(k, g.trigger_index)
            lit_k = g.trigger_index[np.array(lit)]
            assert lit_k.min() == gt.attrs["marker_on_index"] and lit_k.max() == gt.attrs["marker_off_index"] - 1
            exp = log.trigger_origin_us + g.trigger_index * P + raw.timing.exposure_delay_us[t]
            assert np.array_equal(g.os_exposure_us, exp)


def test_ir_markers_project_where_the_calibration_says(raw, tiny_session):
    seq = raw.sequences[PRESS]
    gt = load_groundtruth(tiny_session, PRESS)
    rig = load_rendering_rig(tiny_session)  # the images come from these, not the written calibration
    pos = rig.markers.positions
    checked = 0
    for t in STATIC_TOKENS:
        cal = rig.calibration[t]
        M = cal.world_to_depth()
        ref = project_points(pos, M[:3, :3], M[:3, 3], cal.depth)
        g = gt.cameras[t]
        for r in range(seq.cameras[t].n_frames):
            ir = cv2.imread(str(seq.cameras[t].path("ir", r)), cv2.IMREAD_UNCHANGED)
            n, lab, stats, cent = cv2.connectedComponentsWithStats((ir >= 65535).astype(np.uint8), connectivity=8)
            vis = g.markers_visible[r]
            if not gt.timeline["marker_lit"][g.trigger_index[r]]:
                assert n == 1 and not vis.any()
                continue
            blobs, area = cent[1:], stats[1:, cv2.CC_STAT_AREA]
            assert 0 < len(blobs) <= vis.sum()  # two markers in line of sight may merge into one blob
            d = np.linalg.norm(blobs[:, None] - ref[None], axis=2)
            near = (d < 6.0) & vis[None, :]
            assert np.all(near.any(axis=1))  # every blob is a visible marker
            # Isolated, whole blobs (not clipped by the hand's silhouette) are centred on the projection.
            single = (near.sum(axis=1) == 1) & (area >= 0.8 * np.median(area))
            err = d.min(axis=1)[single]
            assert np.all(err < 0.5), err
            checked += int(single.sum())
    assert checked > 100


def test_pressure_only_while_touching_and_tracks_penetration(raw, gt_press, tiny_session):
    force = raw.sequences[PRESS].load_force()
    kpa = counts_to_kpa(force)
    pad_kpa = gt_press.pressure["pad_kpa"]
    touching = pad_kpa.max(axis=(1, 2)) > 0
    assert touching.any() and not touching.all()
    assert np.all(kpa[~touching].max(axis=(1, 2)) < NOISE_FLOOR_KPA)  # only sub-floor noise without contact
    assert np.all(kpa[touching].max(axis=(1, 2)) > NOISE_FLOOR_KPA)
    pen, f = gt_press.timeline["penetration_m"], gt_press.timeline["force_n"]
    assert np.array_equal(pen > 0, f > 0)
    c = pen > 0
    assert c.sum() >= 3
    order = np.argsort(pen[c])
    assert np.all(np.diff(f[c][order]) > -0.05 * f.max())
    # The raw reading at each frame's pad grid follows the true force.
    raw_f = kpa[gt_press.timeline["pad_frame"]].sum(axis=(1, 2))
    assert np.corrcoef(raw_f, f)[0, 1] > 0.95
    # No pressure in the calibration routine.
    cal_kpa = counts_to_kpa(raw.sequences[CALIB].load_force())
    assert cal_kpa.max() < NOISE_FLOOR_KPA


def test_pad_delay_is_8_ms(raw, gt_press):
    seq = raw.sequences[PRESS]
    p = gt_press.pressure
    jitter = seq.pressure_timestamp_us - p["pad_pressure_time_us"] - 8000  # the USB arrival jitter (500 us sd)
    assert np.abs(jitter).max() <= 3 * 500 + 1 and abs(jitter.mean()) < 300 and jitter.std() > 100
    assert raw.timing.pad_sensor_delay_us == 8000
    # Each grid holds the pressure applied 8 ms before its stamp: compare with the true pressure at the
    # pulses for the 8 ms hypothesis and for 0 / 16 ms.
    force = seq.load_force()
    np.testing.assert_allclose(force, kpa_to_counts(p["pad_kpa"]), rtol=0.15, atol=kpa_to_counts(0.5))
    t_k, grid = gt_press.timeline["os_time_us"], p["grid_kpa"]
    errs = {}
    for delay in (0, 8000, 16000):
        j = np.abs(seq.pressure_timestamp_us[None, :] - (t_k[:, None] + delay)).argmin(axis=1)
        errs[delay] = np.abs(counts_to_kpa(force[j]) - grid).sum()
    assert errs[8000] < errs[0] and errs[8000] < errs[16000]
    j = gt_press.timeline["pad_frame"]
    arrival = p["pad_pressure_time_us"] + 8000  # the stamps without their jitter
    assert np.array_equal(j, np.abs(arrival[None, :] - (t_k[:, None] + 8000)).argmin(axis=1))


def _raycast_mask(vertices, faces, cal, shape):
    """Independent reference: OpenCV undistortion of the pixel centres + trimesh ray casting."""
    H, W = shape
    uv = project_points(vertices, cal.R, cal.T, cal.color)
    x0, y0 = np.floor(uv.min(axis=0) - 3).astype(int).clip(0)
    x1, y1 = np.ceil(uv.max(axis=0) + 3).astype(int)
    x1, y1 = min(x1, W - 1), min(y1, H - 1)
    u, v = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1))
    pix = np.stack([u, v], -1).reshape(-1, 1, 2).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    n = cv2.undistortPoints(pix, cal.color.K, cal.color.dist, criteria=crit).reshape(-1, 2)
    d_cam = np.concatenate([n, np.ones((len(n), 1))], axis=1)
    d_world = d_cam @ cal.R  # R^T d
    origin = np.tile(cal.center, (len(d_world), 1))
    hit = trimesh.Trimesh(vertices, faces, process=False).ray.intersects_any(origin, d_world)
    mask = np.zeros((H, W), bool)
    mask[v.reshape(-1)[hit], u.reshape(-1)[hit]] = True
    return mask


def test_masks_equal_the_hands_projection(bare_hand_session):
    name = "p_001_index_press_high_right"
    gt = load_groundtruth(bare_hand_session, name)
    faces = gt.mesh["faces"]
    ious = []
    contact = np.flatnonzero(gt.timeline["contact"])
    rig = load_rendering_rig(bare_hand_session)  # the cameras the masks were rendered with
    for t in STATIC_TOKENS:
        cal = rig.calibration[t]
        g = gt.cameras[t]
        rows = [r for r in (g.row_of_trigger(int(contact[len(contact) // 2])), len(g.trigger_index) - 1) if r is not None]
        for r in rows[:1] if t not in ("1", "5") else rows:
            k = g.trigger_index[r]
            mask = g.mask(r)
            assert mask.shape == (cal.color.height, cal.color.width)
            ref = _raycast_mask(gt.mesh["vertices"][k].astype(np.float64), faces, cal, mask.shape)
            ious.append((mask & ref).sum() / (mask | ref).sum())
    assert min(ious) >= 0.98, ious


def test_masks_stay_hand_only_with_the_forearm(raw, tiny_session, gt_press):
    faces = gt_press.mesh["faces"]
    rig = load_rendering_rig(tiny_session)
    for t in ("1", "4", "6"):
        cal = rig.calibration[t]
        g = gt_press.cameras[t]
        r = len(g.trigger_index) // 2
        mask = g.mask(r)
        ref = _raycast_mask(gt_press.mesh["vertices"][g.trigger_index[r]].astype(np.float64), faces, cal, mask.shape)
        assert mask.sum() > 50
        assert (mask & ~ref).sum() <= 0.01 * mask.sum()  # never the sleeve
        img = cv2.imread(str(raw.sequences[PRESS].cameras[t].path("color", r)))
        sleeve = ~mask & (img.max(axis=2) < 40)  # dark stocking pixels next to the hand
        assert sleeve.sum() > 20


def test_pool_falls_back_to_fork_when_main_cannot_be_reimported(monkeypatch):
    import sys
    import types

    from egopressure.synth.session import _pool_context

    fake = types.ModuleType("__main__")
    fake.__file__ = "/nonexistent/<stdin>"
    monkeypatch.setitem(sys.modules, "__main__", fake)
    assert _pool_context().get_start_method() == "fork"
    fake.__file__ = __file__
    assert _pool_context().get_start_method() == "spawn"
