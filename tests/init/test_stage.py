import shutil

import h5py
import numpy as np
import pytest

from egopressure.assets import AssetsConfig, ModelFiles
from egopressure.init.config import InitConfig, resolved_models
from egopressure.init.initializer import FLAG_FEW_VIEWS, FLAG_SKIPPED
from egopressure.stages.contract import StageDef, StageRef
from egopressure.stages.init import STAGE


def _user_models(tmp_path, tiny_onnx, tag=""):
    d = tmp_path / f"user{tag}"
    d.mkdir()
    paths = {}
    for role, key in (("segmenter_encoder", "segmenter_encoder"), ("segmenter_decoder", "segmenter_decoder"),
                      ("regressor", "pose_regressor")):
        p = d / f"{key}.onnx"
        shutil.copy(tiny_onnx[key], p)
        paths[role] = str(p)
    return paths


def test_stage_key_follows_the_model_files(tmp_path, tiny_onnx):
    up = [StageRef("s", "ingest", "a" * 32, "x"), StageRef("s", "sync", "b" * 32, "y")]
    paths = _user_models(tmp_path, tiny_onnx)
    cfg = InitConfig(backend="sam+hamer", assets=AssetsConfig(models=ModelFiles(**paths)))
    k1 = STAGE.key(up, cfg)
    assert k1 == STAGE.key(up, cfg)  # stable
    assert k1 != STAGE.key(up, InitConfig())  # other files (the built-in ones)
    # Same bytes elsewhere: the path is config, so the key changes too; same path, new bytes: changes.
    with open(paths["regressor"], "ab") as f:
        f.write(b"\0")
    k2 = STAGE.key(up, cfg)
    assert k2 != k1
    # The code version carries the digest; a downstream stage's key follows init's key.
    assert STAGE.code_version(cfg) != STAGE.code_version(InitConfig())
    downstream = StageDef("pose", code="egopressure.stages.contract", version="1")
    keys = {downstream.key([StageRef("s", "init", k, "z")], None) for k in (k1, k2)}
    assert len(keys) == 2
    # Same files, different threads: still a different key only if the config differs (threads is config).
    assert set(resolved_models(cfg)) == {"segmenter_encoder", "segmenter_decoder", "regressor"}


def test_sam_hamer_backend_needs_paths():
    with pytest.raises(ValueError, match="assets.models.regressor"):
        resolved_models(InitConfig(backend="sam+hamer", assets=AssetsConfig(models=ModelFiles(segmenter_encoder="a",
                                                                                                segmenter_decoder="b"))))
    files = resolved_models(InitConfig(backend="mediapipe"))
    assert files["landmarks"].name == "hand_landmark_full.onnx" and "regressor" not in files


def test_missing_model_file_is_named(tmp_path, tiny_onnx):
    from egopressure.init.initializer import Initializer

    paths = _user_models(tmp_path, tiny_onnx)
    paths["regressor"] = str(tmp_path / "none.onnx")
    with pytest.raises(FileNotFoundError, match="assets.models.regressor"):
        Initializer(InitConfig(backend="sam+hamer", assets=AssetsConfig(models=ModelFiles(**paths))))


@pytest.fixture(scope="module")
def blanked_sequence(tmp_path_factory):
    """A tiny simulated sequence whose camera 3 never sees the hand."""
    from egopressure.synth.config import sim_preset
    from egopressure.synth.session import simulate_session
    from sim_helpers import blank_camera, ingest_and_sync

    root = tmp_path_factory.mktemp("init_stage")
    cfg = sim_preset("tiny", calibration=False, color_scale=0.25, depth_scale=0.5,
                     forearm=True, workers=1)
    session = simulate_session(root / "session", cfg)
    seq = "p_001_index_press_high_right"
    blank_camera(session, seq, "3")
    store, ing, sync = ingest_and_sync(session, seq, root / "store")
    return session, seq, store, ing, sync


@pytest.mark.slow
def test_stage_on_session_with_a_blind_camera(blanked_sequence, tiny_onnx, tmp_path):
    from egopressure.stages.init import run_init
    from egopressure.synth.groundtruth import load_groundtruth

    session, seq, store, ing, sync = blanked_sequence
    paths = _user_models(tmp_path, tiny_onnx)
    # Random-weight models: this checks the per-view bookkeeping, not accuracy.
    cfg = InitConfig(backend="sam+hamer", min_mask_score=0.0, max_residual_px=1e6, keypoint_max_residual_px=1e6,
                     fit_iterations=5, assets=AssetsConfig(models=ModelFiles(**paths)))
    res = run_init(store, ing, sync, cfg)
    assert res.computed
    v3 = 2  # camera "3" in STATIC_TOKENS order
    with h5py.File(res.ref.path, "r") as f:
        T = f["root"].shape[0]
        gt = load_groundtruth(session, seq)
        assert T == gt.n_frames
        assert f["masks"].shape == (T, 7, 360, 640) and f["masks"].dtype == np.uint8
        assert f["masks"].compression == "gzip" and f["masks"].chunks == (1, 1, 360, 640)
        boxes = f["boxes"][()]
        assert np.isnan(boxes[:, v3]).all(), "the blind camera has no box"
        assert not f["has_detection"][:, v3].any() and not f["views_used"][:, v3].any()
        assert f["masks"][:, v3].max() == 0
        assert np.isfinite(boxes[:, [0, 1, 3, 4, 5, 6]]).mean() > 0.8
        used = f["views_used"][()]
        mask_views = f["mask_views"][()]
        # The fitted views: every view whose mask passed the score, triangulation inliers or not.
        np.testing.assert_array_equal(mask_views, f["mask_score"][()] >= cfg.min_mask_score)
        assert not mask_views[:, v3].any() and (mask_views >= used).all()
        flags = f["flags"][()]
        np.testing.assert_array_equal(flags & FLAG_FEW_VIEWS > 0, used.sum(1) < 2)
        for name, shape in (("full_pose", (T, 48)), ("pose_pca", (T, 25)), ("betas", (T, 10)), ("transl", (T, 3)),
                            ("view_pose", (T, 7, 48)), ("view_confidence", (T, 7)), ("mask_score", (T, 7)),
                            ("keypoints", (T, 21, 3))):
            assert f[name].shape == shape, name
        assert np.isnan(f["view_pose"][:, v3]).all()
        assert f.attrs["hand_side"] == "right"
    # Up to date: the second call reads the key only.
    again = run_init(store, ing, sync, cfg)
    assert not again.computed and again.key == res.key


@pytest.mark.slow
def test_calibration_sequence_initializes_only_the_calibration_frames(tmp_path, tiny_onnx):
    """On a β-calibration sequence init runs on the frames t % calibration_frame_stride == 0
    only; the others are written empty and flagged, never dropped."""
    from egopressure.stages.init import run_init
    from egopressure.synth.config import sim_preset
    from egopressure.synth.session import simulate_session
    from sim_helpers import ingest_and_sync

    cfg = sim_preset("tiny", color_scale=0.25, depth_scale=0.5, workers=1)
    session = simulate_session(tmp_path / "session", cfg)
    seq = "p_001_calibration_routine_right"
    store, ing, sync = ingest_and_sync(session, seq, tmp_path / "store")
    paths = _user_models(tmp_path, tiny_onnx)
    icfg = InitConfig(backend="sam+hamer", min_mask_score=0.0, max_residual_px=1e6, keypoint_max_residual_px=1e6,
                      fit_iterations=5, depth_refine=False, calibration_frame_stride=3,
                      assets=AssetsConfig(models=ModelFiles(**paths)))
    res = run_init(store, ing, sync, icfg)
    with h5py.File(res.ref.path, "r") as f:
        T = len(f["flags"])
        off = np.arange(T) % 3 != 0
        flags, det = f["flags"][()], f["has_detection"][()]
        np.testing.assert_array_equal(flags & FLAG_SKIPPED > 0, off)
        assert not det[off].any() and det[~off].any(1).mean() > 0.8
        assert np.isnan(f["transl"][()][off]).all() and np.isnan(f["boxes"][()][off]).all()
        assert f["masks"][np.flatnonzero(off)[0]].max() == 0
        assert np.isfinite(f["transl"][()][~off]).all(1).mean() > 0.8
    assert res.metrics["frames_initialized"] == (~off).sum() < T
