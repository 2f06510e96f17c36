"""PCA of the hand articulation: 45-D axis-angle <-> n PCA coefficients.

Flat-hand convention (the platform's): ``articulation = coeffs @ hands_components[:n]``
(45,) rad, ``hands_mean`` NOT added. ``hands_components`` (45, 45) has one
component per row and is not assumed orthonormal (MANO's is not guaranteed to
be), so the projection solves a least-squares problem.

All functions accept numpy arrays or torch tensors (batched on leading
dimensions) and return the same kind.
"""

from __future__ import annotations

import numpy as np
import torch


def _check_n(components, n: int) -> None:
    if not 1 <= n <= components.shape[0]:
        raise ValueError(f"n must be in [1, {components.shape[0]}], got {n}")


def pca_to_articulation(coeffs, components):
    """coeffs (..., n) -> articulation (..., 45) = coeffs @ components[:n]."""
    n = coeffs.shape[-1]
    _check_n(components, n)
    if torch.is_tensor(coeffs):
        comp = torch.as_tensor(np.array(components) if not torch.is_tensor(components) else components,
                               dtype=coeffs.dtype, device=coeffs.device)
        return coeffs @ comp[:n]
    return np.asarray(coeffs) @ np.asarray(components)[:n]


def articulation_to_pca(articulation, components, n: int):
    """Least-squares coefficients (..., n) whose ``pca_to_articulation`` is closest to articulation (..., 45)."""
    _check_n(components, n)
    if articulation.shape[-1] != components.shape[1]:
        raise ValueError(f"articulation must have shape (..., {components.shape[1]}), got {tuple(articulation.shape)}")
    if torch.is_tensor(articulation):
        comp = torch.as_tensor(np.array(components) if not torch.is_tensor(components) else components,
                               dtype=articulation.dtype, device=articulation.device)[:n]
        # min ||c C - a||: c = a C^T (C C^T)^-1, solved without forming the inverse.
        gram = comp @ comp.T
        rhs = articulation.reshape(-1, comp.shape[1]) @ comp.T
        sol = torch.linalg.solve(gram, rhs.T).T
        return sol.reshape(*articulation.shape[:-1], n)
    comp = np.asarray(components, dtype=np.float64)[:n]
    a = np.asarray(articulation, dtype=np.float64)
    sol, *_ = np.linalg.lstsq(comp.T, a.reshape(-1, comp.shape[1]).T, rcond=None)
    return sol.T.reshape(*a.shape[:-1], n)


def project_articulation(articulation, components, n: int):
    """Closest articulation (..., 45) in the span of the first n components."""
    return pca_to_articulation(articulation_to_pca(articulation, components, n), components)


def fit_articulation_pca(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA basis of articulation samples (N, 45) rad for the flat-hand convention.

    Because the flat-hand convention does not add a mean, the basis is fitted
    to the uncentred second moment (SVD of the raw samples): component k
    (row k) is the k-th principal direction, so span(components[:n]) is the
    best n-dimensional subspace through the flat hand. Returns
    ``components`` (45, 45) orthonormal rows sorted by captured energy,
    ``mean`` (45,) (the samples' mean, MANO's ``hands_mean``) and
    ``explained`` (45,): cumulative fraction of the samples' energy
    (sum of squares) captured by the first k + 1 components.
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 45:
        raise ValueError(f"samples must have shape (N, 45), got {x.shape}")
    # Eigen-decomposition of the 45 x 45 second-moment matrix (any N).
    evals, evecs = np.linalg.eigh(x.T @ x)
    order = np.argsort(evals)[::-1]
    energy = np.clip(evals[order], 0.0, None)
    vt = evecs[:, order].T
    # Sign convention: the largest-magnitude entry of each component is positive.
    signs = np.sign(vt[np.arange(45), np.abs(vt).argmax(axis=1)])
    vt = vt * signs[:, None]
    explained = np.cumsum(energy) / energy.sum()
    return vt, x.mean(axis=0), explained
