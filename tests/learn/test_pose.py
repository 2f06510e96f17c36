"""Predicted poses and the pose benchmark's pieces: MANO frames, Procrustes,
errors, the pose_prediction stage, annotated views, fine-tuning."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from egopressure.learn.pose import (
    InitNetPosePredictor,
    RegressorSettings,
    annotated_pose_views,
    camera_frame_mano,
    evaluate_pose_regressor,
    finetune_pose_regressor,
    mano_forward,
    pose_errors,
    procrustes_align,
    run_pose_prediction,
)

SEQ = "p_001_index_press_high_right"  # the sequence of the `store` fixture (tests/learn/conftest.py)


def test_procrustes_and_pose_errors():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(21, 3)) * 0.05
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    moved = 1.3 * gt @ R.T + [0.1, 0.0, -0.2]
    np.testing.assert_allclose(procrustes_align(moved, gt), gt, atol=1e-12)
    e = pose_errors(moved[None], gt[None])
    assert e["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-9) and e["mpjpe_mm"] > 10
    shifted = gt + [0.2, 0.1, 0.0]  # a translation only: root alignment removes it
    assert pose_errors(shifted[None], gt[None])["mpjpe_mm"] == pytest.approx(0.0, abs=1e-9)
    off = gt.copy()
    off[5:] += [0.01, 0, 0]  # 1 cm on 16 of 21 joints
    assert pose_errors(off[None], gt[None])["mpjpe_mm"] == pytest.approx(10 * 16 / 21)


def test_camera_frame_mano_is_exact():
    rng = np.random.default_rng(1)
    betas, pose, transl = rng.normal(size=10) * 0.5, rng.normal(size=48) * 0.3, rng.normal(size=3) * 0.1
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T = rng.normal(size=3)
    j, v = mano_forward("right", pose, betas, transl)
    pc, tc = camera_frame_mano(pose, betas, transl, R, T, "right")
    jc, vc = mano_forward("right", pc, betas, tc)
    np.testing.assert_allclose(vc[0], v[0] @ R.T + T, atol=1e-12)
    np.testing.assert_allclose(jc[0], j[0] @ R.T + T, atol=1e-12)


def test_pose_prediction_stage_and_predicted_keypoints(store, tmp_path):
    import shutil

    from egopressure.init.training.nets import InitNet
    from egopressure.io.store import Workspace
    from egopressure.learn.datasets import DatasetConfig, PressureDataset, annotated_sequences

    ws0, _ = store
    ws = Workspace(tmp_path / "ws")
    src = ws0.sequence(SEQ)
    shutil.copytree(src.dir, ws.store_root / src.session / SEQ)
    seq = annotated_sequences(ws, [SEQ])[0]
    torch.manual_seed(0)
    pred = InitNetPosePredictor(InitNet(0.5))
    res = run_pose_prediction(ws.sequence(SEQ), seq.ingest, seq.sync, seq.tracking, seq.shape, pred)
    assert res.computed and res.metrics["predictions"] > 40
    again = run_pose_prediction(ws.sequence(SEQ), seq.ingest, seq.sync, seq.tracking, seq.shape, pred)
    assert not again.computed  # keyed on the predictor's weights
    import h5py

    with h5py.File(res.ref.path, "r") as f:
        j = f["joints_cam"][()]
        v = f["vertices_cam"][()]
        assert j.shape[1:] == (8, 21, 3) and v.shape[1:] == (8, 778, 3)
        ok = np.isfinite(j).all(axis=(2, 3))
        assert ok.sum() == res.metrics["predictions"] and (j[ok][..., 2] > 0).all()  # in front of the camera
    seqs = annotated_sequences(ws, [SEQ], need_predictions=True)
    ds = PressureDataset(seqs, "all", DatasetConfig(crop_size=32, keypoints="predicted", mesh="predicted"))
    s = ds[0]
    si, t, ci = s["index"].tolist()
    with h5py.File(res.ref.path, "r") as f:
        cam_j = f["joints_cam"][t, ci].astype(np.float64)
    cam = ds.crop_of(0)
    np.testing.assert_allclose(s["keypoints_depth_mm"].numpy(), (cam_j @ cam.R_v.T)[:, 2] * 1000, rtol=1e-5)
    with pytest.raises(ValueError, match="pose_prediction"):
        PressureDataset(annotated_sequences(ws0.root, [SEQ]), "all", DatasetConfig(keypoints="predicted"))


def test_annotated_views_finetune_and_evaluate(store):
    from egopressure.init.training.nets import InitNet

    _, seq = store
    views = annotated_pose_views([seq], cameras=("1", "4", "d"), frame_stride=2)
    assert len(views) > 6
    v = views[0]
    assert v.mask.shape == v.image.shape[:2] and v.mask.any()
    x0, y0, x1, y1 = v.box
    assert ((v.keypoints_2d[:, 0] >= x0) & (v.keypoints_2d[:, 0] <= x1)).all()
    # the camera-frame MANO parameters reproduce the camera-frame joints
    j, _ = mano_forward(v.side, np.r_[v.global_orient, v.hand_pose], v.betas, v.transl)
    np.testing.assert_allclose(j[0], v.keypoints_cam, atol=2e-5)
    torch.manual_seed(0)
    net = InitNet(0.5)
    before = evaluate_pose_regressor(net, views)
    tuned = finetune_pose_regressor(net, views, RegressorSettings(finetune_steps=3, batch=4))
    after = evaluate_pose_regressor(tuned, views)
    assert np.isfinite([before["mpjpe_mm"], after["mpjpe_mm"], after["pa_mpjpe_mm"]]).all()
    assert after["mpjpe_mm"] != before["mpjpe_mm"]  # the copy was trained, the original not
    assert evaluate_pose_regressor(net, views) == before


def test_load_shipped_regressor_checks_the_weights_against_the_onnx(store, tmp_path):
    """The PyTorch side of a build's pose_regressor.onnx: the build's state_dict
    loads and matches its own ONNX export; another net's weights, a missing
    file or a manifest without the width are refused by name."""
    import json

    from egopressure.init.training.nets import InitNet, export_onnx
    from egopressure.learn.pose import evaluate_pose_predictor, load_shipped_regressor, predictor_from

    _, seq = store
    views = annotated_pose_views([seq], cameras=("1", "d"), frame_stride=4)[:3]
    torch.manual_seed(3)
    built = InitNet(0.25).eval()
    model_dir = tmp_path / "models"
    export_onnx(built, model_dir)
    (model_dir / "manifest.json").write_text(json.dumps({"training": {"width": 0.25}}))
    torch.save(built.state_dict(), tmp_path / "init_net-seed0.pt")

    net = load_shipped_regressor(tmp_path / "init_net-seed0.pt", model_dir, views=views)
    onnx_errors = evaluate_pose_predictor(predictor_from(model_dir / "pose_regressor.onnx"), views)
    assert evaluate_pose_regressor(net, views)["mpjpe_mm"] == pytest.approx(onnx_errors["mpjpe_mm"], abs=0.01)

    torch.manual_seed(4)
    torch.save(InitNet(0.25).state_dict(), tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not the weights of the shipped build"):
        load_shipped_regressor(tmp_path / "other.pt", model_dir, views=views)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_shipped_regressor(tmp_path / "missing.pt", model_dir)
    (model_dir / "manifest.json").write_text("{}")
    with pytest.raises(ValueError, match="training.width"):
        load_shipped_regressor(tmp_path / "init_net-seed0.pt", model_dir)
