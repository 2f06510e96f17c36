"""The geometry of the marker hypothesis search (`egopressure.tracking.identify`):
plane-to-image homographies and the layout's 4-point bases.

A homography is fitted from 4 or more point pairs (normalised DLT,
`fit_homography`), applied in batches (`apply_homography`), built from the
projective bases of two 4-point sets, and tested for being a rigid pose seen
by a calibrated camera (`rotation_defect`). The layout model
(`layout_model`, cached per layout) holds the layout's 4-subsets in convex
position, each with its four cyclic shifts: a few well-conditioned ones
chosen so that any c hidden markers leave one fully visible, and every
usable one for the exhaustive stage.

Units: layout plane coordinates in metres; image points in normalised
camera coordinates (or pixels without intrinsics).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from egopressure.rig.markers import MarkerLayout
from egopressure.tracking.marker_rules import MarkerRules, cross2d, marker_rules

# -- homographies -------------------------------------------------------------------


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of (..., 3) vectors (np.cross without its axis shuffling)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _inv3(A: np.ndarray) -> np.ndarray:
    """Batched inverse of (..., 3, 3) by the adjugate (inf/nan where singular)."""
    a, b, c = A[..., :, 0], A[..., :, 1], A[..., :, 2]
    bc, ca, ab = _cross3(b, c), _cross3(c, a), _cross3(a, b)
    det = np.sum(a * bc, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([bc, ca, ab], axis=-2) / det[..., None, None]


def projective_basis(P: np.ndarray) -> np.ndarray:
    """(..., 4, 2) points -> (..., 3, 3) B mapping e1, e2, e3, (1, 1, 1) onto them."""
    h = np.concatenate([P, np.ones(P.shape[:-1] + (1,))], axis=-1)  # (..., 4, 3)
    A = np.swapaxes(h[..., :3, :], -1, -2)  # columns p1, p2, p3
    lam = np.einsum("...ij,...j->...i", _inv3(A), h[..., 3, :])
    return A * lam[..., None, :]


def fit_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares (normalised DLT) homography (3, 3), dst ~ H src, from
    K >= 4 point pairs (K, 2)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)

    def norm(p):
        c = p.mean(axis=0)
        s = np.sqrt(2.0) / max(float(np.mean(np.sqrt(((p - c) ** 2).sum(axis=1)))), 1e-300)
        return c, s

    cs, ss = norm(src)
    cd, sd = norm(dst)
    a = (src - cs) * ss
    b = (dst - cd) * sd
    n = len(a)
    A = np.zeros((2 * n, 9))
    A[0::2, 0:2], A[0::2, 2] = a, 1.0
    A[0::2, 6:8], A[0::2, 8] = -b[:, :1] * a, -b[:, 0]
    A[1::2, 3:5], A[1::2, 5] = a, 1.0
    A[1::2, 6:8], A[1::2, 8] = -b[:, 1:] * a, -b[:, 1]
    _, vec = np.linalg.eigh(A.T @ A)
    Hn = vec[:, 0].reshape(3, 3)
    Ts = np.array([[ss, 0, -ss * cs[0]], [0, ss, -ss * cs[1]], [0, 0, 1.0]])
    Tdinv = np.array([[1 / sd, 0, cd[0]], [0, 1 / sd, cd[1]], [0, 0, 1.0]])
    H = Tdinv @ Hn @ Ts
    return H / H[2, 2] if abs(H[2, 2]) > 1e-300 else H


def apply_homography(H: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Map points (..., K, 2) with homographies (..., 3, 3) (broadcast) -> (..., K, 2)."""
    P = np.asarray(P, dtype=np.float64)
    Ph = np.concatenate([P, np.ones(P.shape[:-1] + (1,))], axis=-1)
    q = np.einsum("...ij,...kj->...ki", H, Ph)
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[..., :2] / q[..., 2:]


def rotation_defect(H: np.ndarray) -> np.ndarray:
    """How far plane -> normalised-image homographies (..., 3, 3) are from
    [r1 r2 t] of a rigid pose: max(|cos(h1, h2)|, |log(|h1| / |h2|)|), (...)."""
    h1, h2 = H[..., :, 0], H[..., :, 1]
    n1, n2 = np.sqrt(np.sum(h1 * h1, axis=-1)), np.sqrt(np.sum(h2 * h2, axis=-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        defect = np.maximum(np.abs(np.sum(h1 * h2, axis=-1)) / (n1 * n2), np.abs(np.log(n1 / n2)))
    return np.where(np.isfinite(defect), defect, np.inf)


# -- the layout model (cached per layout) ----------------------------------------------


def _quad_shape(Q: np.ndarray) -> np.ndarray:
    """Cyclically ordered quads (..., 4, 2) -> smallest corner-triangle area
    over the squared longest side (0.5 for a square, <= 0 if not convex)."""
    nxt, prv = np.roll(Q, -1, axis=-2), np.roll(Q, 1, axis=-2)
    area = 0.5 * cross2d(nxt - Q, prv - Q)
    side2 = np.sum((nxt - Q) ** 2, axis=-1).max(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return area.min(axis=-1) / side2


def convex_quads(P: np.ndarray, idx: np.ndarray, min_shape: float) -> tuple[np.ndarray, np.ndarray]:
    """Of the 4-subsets `idx` (Q, 4) of points P (n, 2), those in convex
    position with `_quad_shape` >= `min_shape`, reordered cyclically
    (increasing angle about their mean), and their shapes."""
    Q = P[idx]
    c = Q.mean(axis=1, keepdims=True)
    order = np.argsort(np.arctan2(Q[..., 1] - c[..., 1], Q[..., 0] - c[..., 0]), axis=1)
    idx = np.take_along_axis(idx, order, axis=1)
    shape = _quad_shape(P[idx])
    keep = shape >= min_shape
    return idx[keep], shape[keep]


_FOUR_SUBSETS: dict[int, np.ndarray] = {}


def four_subsets(n: int) -> np.ndarray:
    """All 4-subsets of range(n), (C(n, 4), 4)."""
    if n not in _FOUR_SUBSETS:
        _FOUR_SUBSETS[n] = np.array(list(itertools.combinations(range(n), 4)), dtype=np.int64).reshape(-1, 4)
    return _FOUR_SUBSETS[n]


@dataclass(frozen=True)
class BasisSet:
    """Layout 4-subsets for the hypothesis search, with all four cyclic shifts."""

    quads: np.ndarray  # (B, 4) layout rows, positive cyclic order
    inv: np.ndarray  # (B * 4, 3, 3) inverse projective bases
    rows: np.ndarray  # (B * 4, 4) layout rows of each shifted basis

    @staticmethod
    def of(plane: np.ndarray, quads: np.ndarray) -> "BasisSet":
        shifts = np.array([np.roll(np.arange(4), -k) for k in range(4)])
        rows = quads[:, shifts].reshape(-1, 4)
        return BasisSet(quads, _inv3(projective_basis(plane[rows])), rows)


def _select_basis_quads(quads: np.ndarray, n: int, cover: int, budget: int) -> np.ndarray:
    """Greedy set cover: few of `quads` (sorted best-conditioned first) such
    that for any `cover` or fewer hidden markers one quad avoids them all; at
    most `budget` quads."""
    hidden = [frozenset(s) for k in range(cover + 1) for s in itertools.combinations(range(n), k)]
    qsets = [frozenset(q.tolist()) for q in quads]
    uncovered, chosen = set(hidden), []
    while uncovered and len(chosen) < budget:
        gains = [-1 if i in chosen else sum(1 for h in uncovered if not h & q) for i, q in enumerate(qsets)]
        best = int(np.argmax(gains))  # first maximum = best-conditioned
        if gains[best] <= 0:
            break
        chosen.append(best)
        uncovered = {h for h in uncovered if h & qsets[best]}
    return quads[chosen]


@dataclass(frozen=True)
class LayoutModel:
    """A layout's plane coordinates, rules and basis sets for the hypothesis search."""

    plane: np.ndarray  # (N, 2) metres
    plane3: np.ndarray  # (N, 3) metres, z = 0 (PnP object points)
    rules: MarkerRules | None
    bases: tuple[BasisSet, ...]  # bases[c - 1]: any c hidden markers leave one quad visible
    complete: BasisSet  # every usable convex 4-subset

    def basis(self, cover: int) -> BasisSet:
        return self.bases[cover - 1] if cover <= len(self.bases) else self.complete


_CONVEX_EPS = 1e-6
"""Quad shapes below this are collinear within rounding."""


@lru_cache(maxsize=16)
def layout_model(layout: MarkerLayout, budget: int, min_shape: float) -> LayoutModel:
    """The layout's model (cached): covering basis sets of at most `budget`
    quads of shape >= `min_shape`, and the complete set of every convex quad."""
    plane = layout.plane_coordinates()
    n = len(plane)
    # every convex subset for the exhaustive stage (so that a uniqueness test
    # sees every rival), only well-conditioned ones for the covering stages
    quads, shape = convex_quads(plane, four_subsets(n), _CONVEX_EPS)
    order = np.argsort(-shape, kind="stable")
    quads, shape = quads[order], shape[order]
    complete = BasisSet.of(plane, quads)
    good = quads[shape >= min_shape]
    bases = tuple(BasisSet.of(plane, _select_basis_quads(good, n, c, budget)) for c in range(1, max(n - 4, 0)))
    plane3 = np.concatenate([plane, np.zeros((n, 1))], axis=1)
    return LayoutModel(plane, plane3, marker_rules(layout), bases, complete)

