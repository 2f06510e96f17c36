import numpy as np
import torch

from egopressure.hand.lbs import HandLayer
from egopressure.hand.poses import sample_articulations
from egopressure.init.keypoint_fit import fit_mano_to_keypoints


def test_fit_recovers_pose_from_noisy_keypoints(right_hand):
    model = right_hand
    layer = HandLayer(model)
    rng = np.random.default_rng(0)
    T = 3
    art = sample_articulations(rng, T)
    go = rng.normal(0, 0.8, (T, 3))
    fp = np.concatenate([go, art], 1)
    tr = rng.uniform(-0.05, 0.05, (T, 3)) + [0, 0, -0.06]
    betas = np.zeros(10)
    with torch.no_grad():
        kp = layer(torch.zeros(T, 10, dtype=torch.float64), torch.as_tensor(fp), transl=torch.as_tensor(tr)).keypoints
    kp = kp.numpy() + rng.normal(0, 0.001, (T, 21, 3))
    w = np.ones((T, 21))
    w[1, 20] = 0.0  # a missing keypoint
    kp[1, 20] = np.nan
    init_fp = fp + rng.normal(0, 0.15, fp.shape)
    init_tr = tr + rng.normal(0, 0.01, tr.shape)
    fit = fit_mano_to_keypoints(model, kp, w, init_fp, init_tr, betas, iterations=80)
    with torch.no_grad():
        truth = layer(torch.zeros(T, 10, dtype=torch.float64), torch.as_tensor(fp), transl=torch.as_tensor(tr))
    err = np.linalg.norm(fit.keypoints - truth.keypoints.numpy(), axis=-1)
    err0 = np.linalg.norm(layer(torch.zeros(T, 10, dtype=torch.float64), torch.as_tensor(init_fp),
                                transl=torch.as_tensor(init_tr)).keypoints.detach().numpy()
                          - truth.keypoints.numpy(), axis=-1)
    assert np.median(err) < 3.0e-3 and np.median(err0) > 10e-3  # 1 mm noise per axis; init ~cm off
    assert np.all(fit.residual_m < 5e-3)
    assert fit.full_pose.shape == (T, 48) and fit.transl.shape == (T, 3)


def test_frames_without_keypoints_keep_their_init(right_hand):
    model = right_hand
    fp = np.zeros((2, 48))
    fp[:, 0] = 0.3
    tr = np.array([[0.0, 0.0, -0.05], [0.01, 0.0, -0.05]])
    kp = np.full((2, 21, 3), np.nan)
    fit = fit_mano_to_keypoints(model, kp, np.zeros((2, 21)), fp, tr, iterations=5)
    np.testing.assert_array_equal(fit.full_pose, fp)
    np.testing.assert_array_equal(fit.transl, tr)
    assert np.all(np.isnan(fit.residual_m))


def test_fit_betas_moves_shape(right_hand):
    model = right_hand
    layer = HandLayer(model)
    betas = np.zeros(10)
    betas[0] = 1.5
    fp = np.zeros((2, 48))
    tr = np.zeros((2, 3))
    with torch.no_grad():
        kp = layer(torch.as_tensor(np.tile(betas, (2, 1))), torch.as_tensor(fp), transl=torch.as_tensor(tr)).keypoints
    fit = fit_mano_to_keypoints(model, kp.numpy(), np.ones((2, 21)), fp, tr, np.zeros(10), fit_betas=True,
                                iterations=60)
    assert fit.betas[0] > 0.5  # shape directions overlap on 21 keypoints: the size is shared
    assert np.all(fit.residual_m < 2e-3)
