"""Datasets over annotated stores: splits, crop cameras, the pad-homography
pressure image, samples, augmentation, background replacement."""

import cv2
import numpy as np
import pytest
import torch

from egopressure.learn.crops import crop_camera, pad_to_image_homography, pressure_image, undistorted_projection
from egopressure.learn.datasets import (
    CAMERA_SELECTIONS,
    DatasetConfig,
    PressureDataset,
    SplitConfig,
    annotated_sequences,
    build_datasets,
    green_key,
    keypoint_channel,
    participant_split,
    replace_green_background,
    resolve_cameras,
)
from egopressure.learn.models.keypoint_map import KeypointDepthMapConfig, keypoint_depth_map
from egopressure.rig.camera import Intrinsics, look_at, project_points
from egopressure.rig.pad import GRID_COLS, GRID_ROWS, grid_to_pad_xy

SEQ = "p_001_index_press_high_right"


@pytest.fixture(scope="module")
def seqs(sim_session_dir):
    from egopressure.synth.gt_store import build_groundtruth_workspace

    ws = sim_session_dir.parent / "gt-workspace"
    build_groundtruth_workspace(sim_session_dir, ws, sequences=[SEQ])
    return annotated_sequences(ws, [SEQ])


def test_participant_split_paper_and_proportional():
    ids = [f"p_{i:03d}" for i in range(1, 22)]
    s = participant_split(ids)
    assert len(s.test) == 6 and len(s.train) + len(s.val) == 15 and len(s.val) == 3
    assert set(s.train) | set(s.val) | set(s.test) == set(ids) and not set(s.train) & set(s.test)
    assert s.test == tuple(ids[-6:])  # deterministic: the last ids
    s4 = participant_split(["p_004", "p_001", "p_003", "p_002"])
    assert (s4.train, s4.val, s4.test) == (("p_001", "p_002"), ("p_003",), ("p_004",))
    s2 = participant_split(["p_001", "p_002"])
    assert s2.test == ("p_002",) and s2.train == ("p_001",) and s2.val == ()
    chosen = participant_split(ids[:5], SplitConfig(test_participants=("p_001",)))
    assert chosen.test == ("p_001",) and "p_001" not in chosen.train
    with pytest.raises(ValueError, match="p_099"):
        participant_split(ids[:3], SplitConfig(test_participants=("p_099",)))


def test_camera_selections():
    assert resolve_cameras("exo") == ("2", "3", "4", "5") and resolve_cameras("exo_novel") == ("1", "6", "7")
    assert resolve_cameras("ego") == ("d",) and resolve_cameras("1,6") == ("1", "6")
    assert len(CAMERA_SELECTIONS["all"]) == 8
    with pytest.raises(ValueError, match="cameras"):
        resolve_cameras(("9",))


def _camera(dist=None):
    intr = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240, np.zeros(8) if dist is None else dist)
    R, T = look_at(np.array([0.05, 0.35, -0.45]), np.zeros(3))
    return intr, R, T


def test_pressure_image_puts_each_cell_where_it_projects():
    intr, R, T = _camera()
    kpa = np.zeros((GRID_ROWS, GRID_COLS), np.float32)
    r, c = 30, 140
    kpa[r - 1:r + 2, c - 1:c + 2] = 50.0  # a 3 x 3 cell blob around cell (30, 140)
    img = pressure_image(kpa, R, T, intr)
    x, y = grid_to_pad_xy(c + 0.5, r + 0.5)
    uv = project_points(np.array([[x, y, 0.0]]), R, T, intr)[0]
    ys, xs = np.nonzero(img > 1)
    w = img[ys, xs]
    centroid = np.array([np.average(xs, weights=w), np.average(ys, weights=w)])
    assert np.linalg.norm(centroid - uv) < 0.5  # pixels
    # the four grid corners map onto the projected pad corners exactly
    from egopressure.rig.pad import grid_corners, pad_corners_world

    H = pad_to_image_homography(R, T, intr)
    src = np.c_[grid_corners() - 0.5, np.ones(4)] @ H.T
    np.testing.assert_allclose(src[:, :2] / src[:, 2:], project_points(pad_corners_world(), R, T, intr), atol=1e-6)
    # pressure is intensive: the warped image keeps the kPa values
    assert 45 < img.max() <= 50.0 + 1e-3


def test_crop_camera_resamples_the_distorted_image_exactly():
    intr, R, T = _camera(np.array([-0.2, 0.05, 0.001, -0.001, 0, 0, 0, 0]))
    point = np.array([[0.03, -0.02, -0.01]])
    uv = project_points(point, R, T, intr)[0]  # distorted pixel in the recording
    img = np.zeros((intr.height, intr.width), np.float32)
    cv2.circle(img, (int(round(uv[0] * 16)), int(round(uv[1] * 16))), 3 * 16, 1.0, -1, cv2.LINE_AA, shift=4)
    center, _ = undistorted_projection(point, R, T, intr)
    for rot in (0.0, 0.6):
        cam = crop_camera(intr, R, T, center[0] + [8.0, -5.0], 80.0, 96, rot)
        crop = cam.crop_image(img)
        ys, xs = np.nonzero(crop > 0.05)
        w = crop[ys, xs]
        found = np.array([np.average(xs, weights=w), np.average(ys, weights=w)])
        want, z = cam.project(point)
        assert z[0] > 0 and np.linalg.norm(found - want[0]) < 0.35, (rot, found, want)
    # K is a pinhole of the crop: 80 source pixels become 96
    assert cam.K[0, 0] == pytest.approx(intr.fx * 96 / 80)


def test_keypoint_channel_equals_keypoint_depth_map():
    rng = np.random.default_rng(0)
    kp = rng.uniform(-5, 69, (21, 2)).astype(np.float32)
    z = rng.uniform(300, 700, 21).astype(np.float32)
    z[3] = np.nan
    for cfg in (KeypointDepthMapConfig(radius_px=2.5), KeypointDepthMapConfig(radius_px=4.0, depth_scale_mm=500)):
        np.testing.assert_array_equal(keypoint_channel(kp, z, (64, 64), cfg), keypoint_depth_map(kp, z, (64, 64), cfg))


def test_samples_from_an_annotated_store(seqs):
    from egopressure.io.release_schema import read_shape_annotation

    cfg = DatasetConfig(crop_size=64, keypoints="gt", keypoint_map=KeypointDepthMapConfig(radius_px=2.0))
    ds = PressureDataset(seqs, "all", cfg)
    assert len(ds) > 30 and {ci for _, _, ci in ds.samples} == set(range(8))
    ann = read_shape_annotation(seqs[0].shape.path)
    n_contact = 0
    for i in range(0, len(ds), 3):
        s = ds[i]
        assert s["image"].shape == (4, 64, 64) and s["image"].dtype == torch.float32
        assert 0 <= float(s["image"][:3].min()) and float(s["image"][:3].max()) <= 1
        assert s["pressure"].shape == (64, 64) and float(s["pressure"].min()) >= 0
        assert s["valid"].dtype == torch.bool and s["uv_pressure"].shape == (224, 224)
        si, t, ci = s["index"].tolist()
        np.testing.assert_array_equal(s["uv_pressure"].numpy(), ann.uv_pressure_kpa(t))
        # the 2.5D channel is drawn from the projected joints with their depth in mm
        expect = keypoint_channel(s["keypoints_px"].numpy(), s["keypoints_depth_mm"].numpy(), (64, 64), cfg.keypoint_map)
        np.testing.assert_array_equal(s["image"][3].numpy(), expect)
        assert 200 < float(np.nanmedian(s["keypoints_depth_mm"])) < 1500
        # V_hand in the crop camera projects inside the hand-centred crop
        v = s["vertices"].numpy().astype(np.float64)
        K = s["K"].numpy()
        u = v[:, 0] / v[:, 2] * K[0, 0] + K[0, 2]
        w = v[:, 1] / v[:, 2] * K[1, 1] + K[1, 2]
        assert ((u > -1) & (u < 64) & (w > -1) & (w < 64)).mean() > 0.95
        if float(s["pressure"].max()) > 1:
            n_contact += 1
            ys, xs = np.nonzero(s["pressure"].numpy() > 1)
            # pressure lies under the hand: inside the mesh's projected box
            assert u.min() - 2 <= xs.min() and xs.max() <= u.max() + 2 and w.min() - 2 <= ys.min() <= w.max() + 2
    assert n_contact > 0


def test_augmentation_follows_torchs_rng(seqs):
    cfg = DatasetConfig(crop_size=48)
    ds = PressureDataset(seqs, "exo", cfg, augment=True)
    torch.manual_seed(3)
    a = ds[5]
    torch.manual_seed(3)
    b = ds[5]
    torch.manual_seed(4)
    c = ds[5]
    assert torch.equal(a["image"], b["image"]) and torch.equal(a["pressure"], b["pressure"])
    assert not torch.equal(a["image"], c["image"])
    plain = PressureDataset(seqs, "exo", cfg, augment=False)
    assert torch.equal(plain[5]["image"], plain[5]["image"])  # evaluation samples are fixed


def test_background_replacement_keeps_the_pad(seqs):
    ds = PressureDataset(seqs, ("2",), DatasetConfig(crop="pad", crop_size=96, crop_margin=1.6))
    cam = ds.crop_of(0)
    d = ds.data(ds.samples[0][0])
    bgr = cam.crop_image(d.frames.color(ds.samples[0][1], "2"))
    key = green_key(bgr)
    pad = np.zeros(key.shape, np.uint8)
    cv2.fillConvexPoly(pad, np.round(cam.pad_polygon(0.015)).astype(np.int32), 1)
    assert key[pad == 0].mean() > 0.3  # the green surround is visible around the pad
    out = replace_green_background(bgr, cam, np.random.default_rng(0))
    inner = cv2.erode(pad, np.ones((5, 5), np.uint8)) > 0  # the key edge is softened by one pixel
    np.testing.assert_array_equal(out[inner], bgr[inner])  # pad (and the hand on it) untouched
    far = key & (cv2.dilate(pad, np.ones((5, 5), np.uint8)) == 0)
    assert np.abs(out[far].astype(int) - bgr[far].astype(int)).mean() > 20
    assert green_key(out)[far].mean() < 0.5


def test_pad_centred_crop_contains_the_pad(seqs):
    ds = PressureDataset(seqs, "static", DatasetConfig(crop="pad", crop_size=64, crop_margin=1.2))
    for i in range(0, len(ds), 7):
        poly = ds.crop_of(i).pad_polygon()
        assert (poly > -1).all() and (poly < 65).all()


def test_frame_split_blocks_are_disjoint_in_time(seqs):
    data = build_datasets(seqs, DatasetConfig(crop_size=32), SplitConfig(by="frames"))
    tr = {t for _, t, _ in data.train.samples}
    va = {t for _, t, _ in data.val.samples}
    te = {t for _, t, _ in data.test.samples}
    assert tr and te and max(tr) < min(va | te) and (not va or max(va) < min(te))
    assert data.annotation_sources[SEQ].startswith("simulator ground truth")


def test_dataset_key_changes_with_a_new_session_or_a_new_annotation():
    """A trained model's cache key hashes the dataset key: the same sequences
    give the same key in any order; another session's sequence, a re-annotated
    sequence (a new shape-stage key) or another split is another dataset, so
    training runs again."""
    from dataclasses import replace

    from egopressure.learn.datasets import AnnotatedSequence, dataset_key
    from egopressure.stages.contract import StageRef

    def seq(session: str, name: str, shape_key: str = "s1") -> AnnotatedSequence:
        ref = lambda stage, key: StageRef(name, stage, key, f"/{session}/{name}/{stage}.h5", session)  # noqa: E731
        return AnnotatedSequence(ref("ingest", "i1"), ref("sync", "y1"), ref("tracking", "t1"), ref("shape", shape_key))

    cfg, split = DatasetConfig(), SplitConfig()
    a, b = seq("lab-1", "p_001_index_press_high_right"), seq("lab-1", "p_002_index_press_high_right")
    key = dataset_key([a, b], cfg, split)
    assert dataset_key([b, a], cfg, split) == key
    assert dataset_key([a, b, seq("lab-2", "p_003_press_palm_low_left")], cfg, split) != key  # a session added
    assert dataset_key([a, replace(b, shape=replace(b.shape, key="s2"))], cfg, split) != key  # re-annotated
    assert dataset_key([a, b], cfg, SplitConfig(train_cameras=("d",))) != key
