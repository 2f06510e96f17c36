"""Multi-view triangulation: DLT with robust reweighting and view rejection.

The paper resolves HaMeR's per-view scale ambiguity by triangulating the root
joint over the 7 static views. Inputs are *undistorted* pixels (distortion
removed with `egopressure.rig.camera.undistort_pixels`) and 3 x 4 projection
matrices `P = K [R | T]` (world metres -> ideal pixels).

`triangulate_robust`: (1) weighted DLT; (2) iteratively reweighted least
squares with Cauchy weights on the reprojection residuals (scale `sigma_px`);
(3) views whose residual exceeds `max_residual_px` are rejected (worst first,
re-solving each time, while at least `min_views` remain); the answer records
which views were used and every view's residual.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def projection_matrix(K: np.ndarray, R: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(3, 4) P = K [R | T]."""
    return np.asarray(K, dtype=np.float64) @ np.concatenate([np.asarray(R, np.float64),
                                                             np.asarray(T, np.float64).reshape(3, 1)], 1)


def project(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Project world points X (..., 3) with P (3, 4) or (V, 3, 4): ideal pixels (..., 2) / (V, ..., 2)."""
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], -1)
    x = Xh @ np.swapaxes(P, -1, -2) if P.ndim == 2 else np.einsum("vij,...j->v...i", P, Xh)
    return x[..., :2] / x[..., 2:3]


def triangulate_dlt(P: np.ndarray, uv: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Linear (DLT) triangulation of one point: P (V, 3, 4), uv (V, 2) pixels,
    weights (V,) >= 0 (0 drops a view). Returns X (3,) (NaN if < 2 views weigh)."""
    P = np.asarray(P, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    ok = (w > 0) & np.all(np.isfinite(uv), axis=1)
    if ok.sum() < 2:
        return np.full(3, np.nan)
    A = []
    for Pi, (u, v), wi in zip(P[ok], uv[ok], w[ok]):
        # Rows normalised so that each view's weight is comparable across depths.
        r1, r2 = u * Pi[2] - Pi[0], v * Pi[2] - Pi[1]
        A.append(wi * r1 / max(np.linalg.norm(r1[:3]), 1e-12))
        A.append(wi * r2 / max(np.linalg.norm(r2[:3]), 1e-12))
    _, _, vt = np.linalg.svd(np.asarray(A))
    X = vt[-1]
    if abs(X[3]) < 1e-12:
        return np.full(3, np.nan)
    return X[:3] / X[3]


@dataclass(frozen=True)
class Triangulation:
    """`point` (3,) world metres (NaN if fewer than `min_views` usable), `used`
    (V,) bool views kept, `residual_px` (V,) reprojection residual of every
    view with a detection (NaN where none), `n_used`."""

    point: np.ndarray
    used: np.ndarray
    residual_px: np.ndarray

    @property
    def n_used(self) -> int:
        return int(self.used.sum())

    @property
    def ok(self) -> bool:
        return bool(np.all(np.isfinite(self.point)))


def triangulate_robust(P: np.ndarray, uv: np.ndarray, valid: np.ndarray | None = None,
                       weights: np.ndarray | None = None, sigma_px: float = 4.0, max_residual_px: float = 12.0,
                       min_views: int = 2, iterations: int = 5) -> Triangulation:
    """Robust triangulation of one point over V views (see module docstring).

    P (V, 3, 4), uv (V, 2) undistorted pixels, `valid` (V,) bool views with a
    detection, `weights` (V,) prior confidences. A point in front of fewer
    than `min_views` cameras after rejection is NaN."""
    P = np.asarray(P, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    V = len(P)
    valid = np.ones(V, bool) if valid is None else np.asarray(valid, bool).copy()
    valid &= np.all(np.isfinite(uv), axis=1)
    w0 = np.ones(V) if weights is None else np.clip(np.asarray(weights, dtype=np.float64), 1e-6, None)
    used = valid.copy()
    res = np.full(V, np.nan)
    if used.sum() < min_views:
        return Triangulation(np.full(3, np.nan), np.zeros(V, bool), res)

    def solve(mask):
        w = np.where(mask, w0, 0.0)
        X = triangulate_dlt(P, uv, w)
        for _ in range(iterations):
            if not np.all(np.isfinite(X)):
                break
            r = np.linalg.norm(project(P, X) - uv, axis=-1)
            w = np.where(mask, w0 / (1.0 + (r / sigma_px) ** 2), 0.0)
            X = triangulate_dlt(P, uv, w)
        return X

    X = solve(used)
    while True:
        if not np.all(np.isfinite(X)):
            break
        depth = (np.concatenate([X, [1.0]]) @ P[:, 2, :].T)
        r = np.where(valid, np.linalg.norm(project(P, X) - uv, axis=-1), np.nan)
        r[depth <= 0] = np.inf
        res = r
        bad = np.where(used, r, -np.inf)
        worst = int(np.argmax(bad))
        if bad[worst] <= max_residual_px or used.sum() <= min_views:
            break
        used[worst] = False
        X = solve(used)
    if used.sum() < min_views or not np.all(np.isfinite(X)) or np.nanmax(np.where(used, res, 0)) > max_residual_px:
        return Triangulation(np.full(3, np.nan), np.zeros(V, bool), res)
    return Triangulation(X, used, res)


__all__ = ["Triangulation", "project", "projection_matrix", "triangulate_dlt", "triangulate_robust"]
