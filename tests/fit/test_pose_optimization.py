"""Pose optimization (egopressure.fit.pose_optimization): the stage end to
end on the tiny simulated session with the calibrated betas, caching, the
missing-calibration error and fallback, and the translation alignment."""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fit_workspace import POSE_CFG, TIPS, fit_workspace, groundtruth_hand, hand_from_params  # noqa: E402

from egopressure.fit.calibration import CalibrationMissingError  # noqa: E402
from egopressure.fit.config import PoseConfig, RenderObjectiveConfig  # noqa: E402
from egopressure.fit.pose_optimization import (FLAG_BETAS_FALLBACK, FLAG_REVERTED, LOSS_NAMES, Fitter,  # noqa: E402
                                               align_translation, pose_optimization)
from egopressure.stages.pose import run_pose  # noqa: E402


@pytest.fixture(scope="module")
def ws(sim_session_dir, tmp_path_factory):
    return fit_workspace(sim_session_dir, tmp_path_factory.mktemp("fit"))


def test_pose_layout(ws):
    with h5py.File(ws.pose.ref.path, "r") as f:
        T = len(f["has_annotation"])
        shapes = {"full_pose": (T, 48), "pose_pca": (T, 25), "transl": (T, 3), "betas": (T, 10),
                  "vertices": (T, 778, 3), "joints": (T, 21, 3), "normals": (T, 778, 3),
                  "losses": (T, len(LOSS_NAMES))}
        for k, shape in shapes.items():
            assert f[k].shape == shape, k
        ann = f["has_annotation"][()]
        assert ann.sum() == ws.pose.metrics["frames_annotated"] > 0
        assert np.isfinite(f["joints"][()][ann]).all() and np.isnan(f["joints"][()][~ann]).all()
        assert np.all(f["flags"][()][~ann] != 0) and np.all((f["flags"][()][ann] & ~np.uint8(FLAG_REVERTED)) == 0)
        with h5py.File(ws.calibration.ref.path, "r") as c:
            assert np.allclose(f["betas"][()], c["betas"][()][None])
        assert f.attrs["betas_source"] == f"calibration:{ws.calibration_seq.name}"
        # full_pose / transl / betas reproduce the stored joints.
        J, _ = hand_from_params(f["betas"][()][ann], f["full_pose"][()][ann], f["transl"][()][ann])
        assert np.abs(J - f["joints"][()][ann]).max() < 1e-4


def test_pose_beats_init(ws):
    seq = ws.gesture_seq
    J_gt, V_gt, _ = groundtruth_hand(ws.session_dir, seq.name)
    with h5py.File(seq.init.path, "r") as f:
        J_init, _ = hand_from_params(f["betas"][()], f["full_pose"][()], f["transl"][()])
    with h5py.File(ws.pose.ref.path, "r") as f:
        ann, J, V = f["has_annotation"][()], f["joints"][()], f["vertices"][()]
    e = np.linalg.norm(J[ann] - J_gt[ann], axis=-1)
    e0 = np.linalg.norm(J_init[ann] - J_gt[ann], axis=-1)
    assert e.mean() < 0.6 * e0.mean(), (e.mean(), e0.mean())
    assert e[:, TIPS].mean() < 0.7 * e0[:, TIPS].mean()
    assert e.mean() < 0.008
    assert np.linalg.norm(V[ann] - V_gt[ann], axis=-1).mean() < 0.008


def test_pose_cached(ws):
    seq = ws.gesture_seq
    again = run_pose(seq.store, seq.ingest, seq.sync, seq.init, ws.calibration.ref, POSE_CFG, device="cpu")
    assert again.computed is False and again.key == ws.pose.key


def test_pose_without_calibration(ws, tmp_path):
    seq = ws.gesture_seq
    with pytest.raises(CalibrationMissingError, match=seq.name) as exc:
        run_pose(seq.store, seq.ingest, seq.sync, seq.init, None, POSE_CFG.model_copy(update={"betas_fallback": "error"}),
                 device="cpu")
    assert "betas_fallback" in str(exc.value)
    # The fallback to init's betas runs and flags every annotated frame (copied store: the shared one keeps its pose).
    import shutil

    from egopressure.io.store import SequenceStore

    shutil.copytree(seq.store.dir, tmp_path / "store" / seq.name)
    store = SequenceStore(tmp_path / "store", seq.name)
    from sim_setup import _ref

    quick = PoseConfig(render=RenderObjectiveConfig(crop_schedule=((16, 1),)), first_batch_iterations_factor=1.0,
                       betas_fallback="init", weight_intersection=0.0)
    r = run_pose(store, _ref(store, "ingest"), _ref(store, "sync"), _ref(store, "init"), None, quick, device="cpu")
    with h5py.File(r.ref.path, "r") as f:
        ann, flags = f["has_annotation"][()], f["flags"][()]
        assert f.attrs["betas_source"] == "init-fallback"
    assert ann.any() and np.all(flags[ann] & FLAG_BETAS_FALLBACK)


def test_usable_views_follow_the_configured_view_set(ws):
    """"masked" fits every view with a kept mask, "triangulated" only init's
    root-triangulation inliers; an init file without `mask_views` (the
    stand-in here) falls back to `views_used`."""
    from egopressure.fit.inputs import InitEstimate
    from egopressure.fit.observations import ObservationSource
    from egopressure.io.frames import SequenceFrames

    seq = ws.gesture_seq
    est = InitEstimate.load(seq.init)
    est.close()
    np.testing.assert_array_equal(est.mask_views, est.views_used)
    est.views_used = est.views_used.copy()
    est.views_used[:, 1] = False  # the triangulation rejected view 1, its mask was kept
    with SequenceFrames(seq.ingest, seq.sync) as frames:
        masked = ObservationSource(frames, est, RenderObjectiveConfig(), "cpu").usable_views()
        tri = ObservationSource(frames, est, RenderObjectiveConfig(views="triangulated"), "cpu").usable_views()
    assert masked[:, 1].any() and not tri[:, 1].any()
    others = [0, 2, 3, 4, 5, 6]
    np.testing.assert_array_equal(masked[:, others], tri[:, others])


def test_align_translation_recovers_a_shift(ws):
    """From the ground-truth pose moved by 15 mm, two Gauss-Newton steps of the
    silhouette centroids and median depths bring every frame back within 5 mm."""
    from egopressure.fit.inputs import InitEstimate
    from egopressure.fit.observations import ObservationSource
    from egopressure.hand.pca import articulation_to_pca
    from egopressure.io.frames import SequenceFrames
    from egopressure.synth import load_groundtruth

    seq = ws.gesture_seq
    gt = load_groundtruth(ws.session_dir, seq.name)
    cfg = PoseConfig()
    fitter = Fitter(cfg.assets, "right", cfg.render, "cpu")
    est = InitEstimate.load(seq.init)
    with SequenceFrames(seq.ingest, seq.sync) as frames:
        src = ObservationSource(frames, est, cfg.render, fitter.device)
        fr = np.flatnonzero(src.usable_views().sum(1) >= 2)[:4]
        views = src.batch(fr, 32)
    est.close()
    fp = gt.mano["full_pose"][fr]
    betas = fitter.tensor(gt.mano["betas"])
    orient = fitter.tensor(fp[:, :3])
    pca = fitter.tensor(articulation_to_pca(fp[:, 3:], fitter.components, cfg.n_pca))
    true = fitter.tensor(gt.mano["transl"][fr])
    shift = fitter.tensor(np.array([[0.012, -0.006, 0.006]]))
    moved = align_translation(fitter, betas, orient, pca, true + shift, views)
    err0 = (shift.norm() * 1000).item()
    err = ((moved - true).norm(dim=-1) * 1000).max().item()
    assert err < 5.0 and err < 0.35 * err0, (err, err0)
    assert torch.isfinite(moved).all()


def test_a_frame_the_iterations_leave_worse_keeps_its_start(ws):
    """Started at the ground truth with learning rates far too large, the
    iterations throw every frame off: with `revert_diverged` each keeps its
    start (and says so), without it the result is worse than the start."""
    from egopressure.fit.inputs import InitEstimate
    from egopressure.fit.observations import ObservationSource
    from egopressure.fit.pose_optimization import _frame_objective
    from egopressure.hand.pca import articulation_to_pca
    from egopressure.io.frames import SequenceFrames
    from egopressure.synth import load_groundtruth

    seq = ws.gesture_seq
    gt = load_groundtruth(ws.session_dir, seq.name)
    cfg = PoseConfig(lr_orient=1.0, lr_pose=3.0, lr_transl=0.05, align_translation=False,
                     render=RenderObjectiveConfig(crop_schedule=((32, 6),)))
    fitter = Fitter(cfg.assets, "right", cfg.render, "cpu")
    est = InitEstimate.load(seq.init)
    with SequenceFrames(seq.ingest, seq.sync) as frames:
        src = ObservationSource(frames, est, cfg.render, fitter.device)
        fr = np.flatnonzero(src.usable_views().sum(1) >= 2)[:3]
        fp = gt.mano["full_pose"][fr]
        start = {"orient": fp[:, :3], "pca": articulation_to_pca(fp[:, 3:], fitter.components, cfg.n_pca),
                 "transl": gt.mano["transl"][fr]}
        betas = fitter.tensor(gt.mano["betas"])
        kept = pose_optimization(fitter, src, fr, betas, start, cfg)
        thrown = pose_optimization(fitter, src, fr, betas, start, cfg, revert_diverged=False)
        views = src.batch(fr, 32)
        def objective(orient, pca, transl):
            return _frame_objective(fitter, betas, *(fitter.tensor(x) for x in (orient, pca, transl)), views, cfg)

        at_start = objective(start["orient"], start["pca"], start["transl"])
        assert (objective(thrown.orient, thrown.pca, thrown.transl) > at_start).all()
    est.close()
    assert kept.reverted.all() and not thrown.reverted.any()
    np.testing.assert_allclose(kept.transl, start["transl"], atol=1e-6)
    np.testing.assert_allclose(kept.pca, start["pca"], atol=1e-5)
    assert FLAG_REVERTED == 8


def test_backward_pass_recovers_a_first_batch_lost_from_init(ws):
    """The first batch has no predecessor to warm-start from: started from an
    init turned 2 rad about the vertical, it ends far off. The backward pass
    restarts it from the second batch's first frame and brings it back; the
    later batches stay exactly as the forward pass left them."""
    from scipy.spatial.transform import Rotation

    from egopressure.fit.inputs import InitEstimate
    from egopressure.fit.observations import ObservationSource
    from egopressure.fit.pose_optimization import optimize_sequence
    from egopressure.io.frames import SequenceFrames
    from egopressure.synth import load_groundtruth

    seq = ws.gesture_seq
    gt = load_groundtruth(ws.session_dir, seq.name)
    J_gt, _, _ = groundtruth_hand(ws.session_dir, seq.name)
    cfg = PoseConfig(batch_size=3, first_batch_iterations_factor=1.0,
                     render=RenderObjectiveConfig(crop_schedule=((32, 8),)))
    fitter = Fitter(cfg.assets, "right", cfg.render, "cpu")
    est = InitEstimate.load(seq.init)
    with SequenceFrames(seq.ingest, seq.sync) as frames:
        src = ObservationSource(frames, est, cfg.render, fitter.device)
        fr = np.flatnonzero(src.usable_views().sum(1) >= 2)[:6]
        est.full_pose, est.transl, est.pose_pca = est.full_pose.copy(), est.transl.copy(), None
        est.full_pose[fr], est.transl[fr] = gt.mano["full_pose"][fr], gt.mano["transl"][fr]
        turned = Rotation.from_rotvec([0.0, 0.0, 2.0]) * Rotation.from_rotvec(est.full_pose[fr[:3], :3])
        est.full_pose[fr[:3], :3] = turned.as_rotvec()
        on = optimize_sequence(fitter, src, est, gt.mano["betas"], cfg, frames=fr)
        off = optimize_sequence(fitter, src, est, gt.mano["betas"], cfg.model_copy(update={"backward_pass": False}),
                                frames=fr)
    est.close()

    def err(res, f):
        return np.linalg.norm(res.keypoints[f] - J_gt[f], axis=-1).mean()

    assert err(off, fr[:3]) > 0.02, "the turned first batch should stay lost without the backward pass"
    assert err(on, fr[:3]) < 0.3 * err(off, fr[:3]), (err(on, fr[:3]), err(off, fr[:3]))
    np.testing.assert_array_equal(on.keypoints[fr[3:]], off.keypoints[fr[3:]])


def test_a_frame_with_one_usable_view_is_flagged_not_fitted(ws, tmp_path):
    """Init keeps one view's mask at two frames: the pose stage leaves them unannotated with
    FLAG_FEW_VIEWS (no crash, NaN outputs there), fits the others, and the shape stage after it
    skips them too."""
    import shutil

    from sim_setup import _ref

    from egopressure.fit.config import ShapeConfig
    from egopressure.fit.pose_optimization import FLAG_FEW_VIEWS
    from egopressure.io.store import SequenceStore
    from egopressure.stages.shape import run_shape

    seq = ws.gesture_seq
    shutil.copytree(seq.store.dir, tmp_path / "store" / seq.name)
    store = SequenceStore(tmp_path / "store", seq.name)
    few = np.array([3, 4])
    with h5py.File(store.stage_path("init"), "r+") as f:
        # the init stand-in's kept masks are its views_used (a file without mask_views)
        names = [n for n in ("mask_views", "views_used") if n in f]
        keep = f[names[0]][()]
        assert keep[few].sum(1).min() >= 2, "the frames had several views"
        keep[few, 1:] = False
        keep[few, 0] = True
        for n in names:
            f[n][...] = keep
    quick = PoseConfig(render=RenderObjectiveConfig(crop_schedule=((16, 2),)), first_batch_iterations_factor=1.0,
                       weight_intersection=0.0)
    r = run_pose(store, _ref(store, "ingest"), _ref(store, "sync"), _ref(store, "init"), ws.calibration.ref, quick,
                 device="cpu")
    with h5py.File(r.ref.path, "r") as f:
        ann, flags, joints = f["has_annotation"][()], f["flags"][()], f["joints"][()]
    assert not ann[few].any() and np.all(flags[few] & FLAG_FEW_VIEWS)
    assert np.isnan(joints[few]).all()
    others = np.setdiff1d(np.flatnonzero(keep.sum(1) >= 2), few)
    assert ann[others].all() and not np.any(flags[others] & FLAG_FEW_VIEWS)
    shape = ShapeConfig(render=RenderObjectiveConfig(crop_schedule=((16, 1),)), pressure_iterations=1)
    s = run_shape(store, _ref(store, "ingest"), _ref(store, "sync"), _ref(store, "init"), r.ref, shape, device="cpu")
    with h5py.File(s.ref.path, "r") as f:
        assert not f["has_annotation"][()][few].any() and np.isnan(f["vertices"][()][few]).all()
        assert (f["has_annotation"][()] == ann).all()
