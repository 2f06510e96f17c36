"""Fit the MANO-format hand to triangulated 3D keypoints (least squares).

Used by the MediaPipe backend (its 21 landmarks, triangulated over the static
views) and, optionally, to refine the regressor's single-view initialization
with every view's keypoints. Unknowns per frame: global orientation (3) and
articulation (45 axis-angle) or its PCA coefficients, translation (3); the
shape (10) is fixed or fitted once for the whole batch with an l2 prior.

    min  sum_t sum_k w_tk |MANO(betas, pose_t)_k + transl_t - X_tk|^2
         + prior_weight * |art_t - art_init_t|^2 + betas_weight * |betas|^2

solved with L-BFGS-B (scipy, gradients from the torch forward) over all
frames at once (float64, CPU). Frames
whose keypoints carry no weight keep their initialization.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from egopressure.hand.lbs import HandLayer
from egopressure.hand.model import HandModel


@dataclass(frozen=True)
class KeypointFit:
    """Result per frame: `full_pose` (T, 48) rad, `transl` (T, 3) m, `betas`
    (10,), `residual_m` (T,) weighted RMS keypoint distance after the fit (NaN
    where no keypoint weighed), `keypoints` (T, 21, 3) of the fitted hand."""

    full_pose: np.ndarray
    transl: np.ndarray
    betas: np.ndarray
    residual_m: np.ndarray
    keypoints: np.ndarray


def fit_mano_to_keypoints(model: HandModel | HandLayer, keypoints: np.ndarray, weights: np.ndarray,
                          init_full_pose: np.ndarray, init_transl: np.ndarray, betas: np.ndarray | None = None,
                          fit_betas: bool = False, prior_weight: float = 1e-4, betas_weight: float = 1e-7,
                          iterations: int = 60) -> KeypointFit:
    """Least-squares MANO fit to keypoints (see module docstring).

    keypoints (T, 21, 3) world metres (NaN allowed where weight 0), weights
    (T, 21) >= 0, init_full_pose (T, 48), init_transl (T, 3), betas (10,)."""
    layer = model if isinstance(model, HandLayer) else HandLayer(model)
    kp = np.asarray(keypoints, dtype=np.float64)
    T = kp.shape[0]
    if kp.shape != (T, 21, 3):
        raise ValueError(f"keypoints must have shape (T, 21, 3), got {kp.shape}")
    w = np.asarray(weights, dtype=np.float64).reshape(T, 21)
    w = np.where(np.all(np.isfinite(kp), -1), np.clip(w, 0, None), 0.0)
    kp = np.nan_to_num(kp)
    fp0 = np.asarray(init_full_pose, dtype=np.float64).reshape(T, 48)
    tr0 = np.asarray(init_transl, dtype=np.float64).reshape(T, 3)
    b0 = np.zeros(10) if betas is None else np.asarray(betas, dtype=np.float64).reshape(10)
    tk, tw = torch.as_tensor(kp), torch.as_tensor(w)
    art0 = torch.as_tensor(fp0[:, 3:])
    norm = max(float(w.sum()), 1e-9)

    def unpack(x: np.ndarray):
        t = torch.as_tensor(x)
        go, art, tr = t[:3 * T].view(T, 3), t[3 * T:48 * T].view(T, 45), t[48 * T:51 * T].view(T, 3)
        bt = t[51 * T:].view(1, 10) if fit_betas else torch.as_tensor(b0[None])
        return go, art, tr, bt

    def loss_grad(x: np.ndarray) -> tuple[float, np.ndarray]:
        xt = torch.tensor(x, requires_grad=True)
        go, art, tr, bt = unpack(xt)  # views of xt: gradients flow to it
        out = layer(bt.expand(T, 10), torch.cat([go, art], 1), transl=tr)
        d2 = ((out.keypoints - tk) ** 2).sum(-1)
        loss = (tw * d2).sum() / norm + prior_weight * ((art - art0) ** 2).sum() / T
        if fit_betas:
            loss = loss + betas_weight * (bt ** 2).sum()
        loss.backward()
        return float(loss.detach()), xt.grad.numpy().astype(np.float64)

    x0 = np.concatenate([fp0[:, :3].ravel(), fp0[:, 3:].ravel(), tr0.ravel()] + ([b0] if fit_betas else []))
    x = x0
    if norm > 1e-9:
        # scipy's L-BFGS-B with the torch gradient (torch.optim would import torch._dynamo: seconds).
        from scipy.optimize import minimize

        x = minimize(loss_grad, x0, jac=True, method="L-BFGS-B",
                     options={"maxiter": int(iterations), "ftol": 1e-14, "gtol": 1e-10}).x
    with torch.no_grad():
        go, art, tr, bt = unpack(x)
        out = layer(bt.expand(T, 10), torch.cat([go, art], 1), transl=tr)
        d2 = ((out.keypoints - tk) ** 2).sum(-1).numpy()
    fp = torch.cat([go, art], 1).numpy().copy()
    trn = tr.numpy().copy()
    betas_out = bt.numpy()[0].copy()
    wsum = w.sum(1)
    resid = np.where(wsum > 0, np.sqrt((w * d2).sum(1) / np.maximum(wsum, 1e-12)), np.nan)
    keep = wsum <= 0
    fp[keep], trn[keep] = fp0[keep], tr0[keep]
    return KeypointFit(fp, trn, betas_out, resid, out.keypoints.numpy())


__all__ = ["KeypointFit", "fit_mano_to_keypoints"]
