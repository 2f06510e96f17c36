"""Marker identification: which detected IR blob is which marker.

Two paths, both ending in the same verification:

1. The paper's Algorithm "Identify Marker" (supplementary, "Details about
   Active IR Marker"), run on the undistorted blob centroids when as many
   blobs as markers were found:

   - the closest pair of points is the anchor {M, 0};
   - the side of the vector between them with more markers is its right,
     which makes the start point M and the end point 0;
   - 2 and 4 are the markers aligned with M-0 on the same side of M, 2 the
     closer to M;
   - L is the marker closest to the line through (0, M, 2, 4) on 0's side;
   - on the line from 0 through the centroid of all markers, 3 is the marker
     isolated on its side (of those not yet labelled);
   - 5 is the unlabelled marker closest to that line;
   - 1 and R by proximity to the line 2-5, 1 the closer.

   The geometric facts the program relies on (which marker plays which role,
   on which side of M the collinear pair lies, on which side of the centroid
   line 3 lies) are not hard-coded: `derive_marker_rules` runs the same
   program on the layout's own plane coordinates, so any layout with the
   paper's structure works, whatever its ids and exact positions.

2. A hypothesis search for every other case (a marker hidden, a spurious
   blob, a layout without the paper's structure, or a view so oblique that a
   rule flips): every 4-subset of blobs in convex position is matched, in
   cyclic order, against well-spread 4-subsets of the layout (a homography
   keeps convexity and, seen from the upper hemisphere, orientation); each
   match defines a homography, calibrated cameras prune those that are no
   rotation, and the rest are scored by how many markers they predict on a
   blob. The best distinct hypotheses are refined on their inliers. The
   layout subsets escalate: first a few that stay fully visible with as many
   hidden markers as the blob count suggests, then more, up to every convex
   subset, until the subsets cover every labelling that could beat the best
   one found (or tie it, for few markers), within `max_hypotheses`.

Verification: a labelling is accepted only if the best rigid pose of its
markers (PnP, IPPE, camera above the pad; a homography when no intrinsics are
given) reprojects every labelled blob within `verify_tolerance_px`, and, for
the search, if no different labelling explains as many blobs about as well.
Labellings of few markers (< `unique_markers`) are only accepted after the
search has seen every rival that could explain as many. Ambiguous frames are
rejected, never guessed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from egopressure.rig.camera import Intrinsics
from egopressure.rig.markers import MarkerLayout
from egopressure.tracking.config import IdentificationConfig

PAPER_ROLES: tuple[str, ...] = ("M", "0", "2", "4", "L", "3", "5", "1", "R")
"""The roles of the paper's program, in the order it assigns them."""
COLLINEAR_TOL = 1e-3
"""Deriving the rules from a layout: markers within this fraction of the
layout's diameter from the line M-0 count as aligned with it (positions are
exact there; in images the program takes the two closest instead)."""


# -- results -------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerIdentification:
    """Identified markers of one IR frame.

    - `ok`: True when the labelling was accepted (>= `min_markers`, verified,
      unambiguous); otherwise `reason` says why and the arrays are empty.
    - `marker_index`: (K,) int, rows of the layout.
    - `blob_index`: (K,) int, rows of the input points.
    - `points_px`: (K, 2) float64, the input (distorted) pixel coordinates.
    - `ids`: (K,) the marker ids.
    - `residual_px`: RMS distance (pixels) of the labelled points from the
      verifying homography.
    - `method`: "rules" (the paper's program) or "search".
    """

    ok: bool
    reason: str = ""
    marker_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    blob_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    points_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    ids: tuple[str, ...] = ()
    residual_px: float = float("nan")
    method: str = ""

    @property
    def n_markers(self) -> int:
        return int(len(self.marker_index))

    def as_dict(self) -> dict[str, np.ndarray]:
        """Marker id -> (2,) pixel coordinates."""
        return {i: p for i, p in zip(self.ids, self.points_px)}


def _rejected(reason: str) -> MarkerIdentification:
    return MarkerIdentification(ok=False, reason=reason)


# -- the paper's program -------------------------------------------------------


@dataclass(frozen=True)
class MarkerRules:
    """What the paper's program needs to know about one layout, derived from it.

    - `roles`: paper role ("M", "0", "2", ...) -> layout row.
    - `collinear_side`: +1 if 2 and 4 lie on 0's side of M along M -> 0, else -1.
    - `isolated_side`: sign of cross(centroid - 0, p - 0) of marker 3.
    - `margins`: how decisive each step of the program is on the layout
      itself (larger is more robust to perspective): for "closest" steps the
      runner-up's distance over the winner's; for "3", the smallest distance
      of a candidate from the centroid line over the M-0 distance.
    """

    roles: dict[str, int]
    collinear_side: int
    isolated_side: int
    margins: dict[str, float]

    def role_of(self) -> dict[int, str]:
        return {v: k for k, v in self.roles.items()}


class RuleFailure(Exception):
    """The paper's program found no unique answer (a rule could not be applied)."""


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _line_distance(p: np.ndarray, a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance of points p (..., 2) from the line through a with direction d."""
    return np.abs(_cross(d, p - a)) / max(float(np.linalg.norm(d)), 1e-300)


def _ratio(values: np.ndarray) -> float:
    """Runner-up / winner of the smallest values (inf with a single value)."""
    if len(values) < 2:
        return float("inf")
    v = np.sort(values)
    return float(v[1] / v[0]) if v[0] > 0 else float("inf")


def run_rule_program(points: np.ndarray, rules: MarkerRules | None = None,
                     collinear_tol: float | None = None) -> tuple[dict[str, int], dict[str, float], int, int]:
    """The paper's Algorithm "Identify Marker" on 9 points (9, 2).

    With `rules` (image mode) the layout-derived sides are used; without
    (derivation mode) they are found, with `collinear_tol` (same units as the
    points) deciding which markers are aligned with M-0.
    Returns (role -> point row, margins, collinear_side, isolated_side);
    raises `RuleFailure` when a rule has no unique answer.
    """
    P = np.asarray(points, dtype=np.float64)
    n = len(P)
    if n != len(PAPER_ROLES):
        raise RuleFailure(f"the paper's program needs {len(PAPER_ROLES)} markers, got {n}")
    margins: dict[str, float] = {}
    free = set(range(n))

    # 1. the closest pair is the anchor {M, 0}
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    iu = np.triu_indices(n, 1)
    pair_d = D[iu]
    k = int(np.argmin(pair_d))
    i, j = int(iu[0][k]), int(iu[1][k])
    margins["anchor"] = _ratio(pair_d)
    # 2. orient: more markers on the right of M -> 0
    others = np.array([q for q in range(n) if q not in (i, j)])
    side = np.sign(_cross(P[j] - P[i], P[others] - P[i]))
    right, left = int(np.sum(side > 0)), int(np.sum(side < 0))
    if right == left:
        raise RuleFailure("as many markers on either side of the anchor pair")
    m, z = (i, j) if right > left else (j, i)
    margins["orientation"] = max(right, left) / max(min(right, left), 0.5)
    roles = {"M": m, "0": z}
    free -= {m, z}
    u = P[z] - P[m]
    u /= np.linalg.norm(u)

    # 3. 2 and 4: aligned with M-0, on one side of M; 2 the closer to M
    cand = np.array(sorted(free))
    t = (P[cand] - P[m]) @ u
    dist = _line_distance(P[cand], P[m], u)
    if rules is None:
        tol = collinear_tol if collinear_tol is not None else COLLINEAR_TOL * float(D.max())
        aligned = cand[dist <= tol]
        if len(aligned) != 2:
            raise RuleFailure(f"{len(aligned)} markers aligned with M-0 (the program needs 2)")
        sides = np.sign((P[aligned] - P[m]) @ u)
        if sides[0] != sides[1] or sides[0] == 0:
            raise RuleFailure("the markers aligned with M-0 are not on one side of M")
        collinear_side = int(sides[0])
        rest = dist[dist > tol]
        margins["collinear"] = float(rest.min() / max(dist[dist <= tol].max(), 1e-12 * D.max())) if len(rest) else float("inf")
    else:
        collinear_side = rules.collinear_side
        ok = np.sign(t) == collinear_side
        if int(ok.sum()) < 2:
            raise RuleFailure("fewer than 2 markers on the collinear side of M")
        order = np.argsort(dist[ok])
        aligned = cand[ok][order[:2]]
        margins["collinear"] = float(dist[ok][order[2]] / max(dist[ok][order[1]], 1e-300)) if ok.sum() > 2 else float("inf")
    ta = np.abs((P[aligned] - P[m]) @ u)
    if ta[0] == ta[1]:
        raise RuleFailure("the markers aligned with M-0 are equally far from M")
    two, four = (aligned[0], aligned[1]) if ta[0] < ta[1] else (aligned[1], aligned[0])
    roles["2"], roles["4"] = int(two), int(four)
    free -= {int(two), int(four)}

    # 4. L: closest to the line through (0, M, 2, 4), on 0's side (of M)
    line_pts = P[[z, m, two, four]]
    c = line_pts.mean(axis=0)
    _, _, vt = np.linalg.svd(line_pts - c)
    d = vt[0] if vt[0] @ u > 0 else -vt[0]
    cand = np.array(sorted(free))
    on0 = ((P[cand] - P[m]) @ d) > 0
    if not on0.any():
        raise RuleFailure("no marker on 0's side of the line M-0")
    dl = _line_distance(P[cand[on0]], c, d)
    roles["L"] = int(cand[on0][np.argmin(dl)])
    margins["L"] = _ratio(dl)
    free.discard(roles["L"])

    # 5. 3: isolated on its side of the line from 0 through the centroid
    g = P.mean(axis=0)
    w = g - P[z]
    cand = np.array(sorted(free))
    s = np.sign(_cross(w, P[cand] - P[z]))
    if rules is None:
        pos, neg = int(np.sum(s > 0)), int(np.sum(s < 0))
        if sorted((pos, neg)) != [1, len(cand) - 1]:
            raise RuleFailure(f"no marker isolated on its side of the centroid line ({pos} vs {neg})")
        isolated_side = 1 if pos == 1 else -1
    else:
        isolated_side = rules.isolated_side
    alone = cand[s == isolated_side]
    if len(alone) != 1 or np.sum(s == -isolated_side) != len(cand) - 1:
        raise RuleFailure("no marker isolated on its side of the centroid line")
    roles["3"] = int(alone[0])
    margins["3"] = float(_line_distance(P[cand], P[z], w).min() / D[m, z])
    free.discard(roles["3"])

    # 6. 5: closest to the centroid line
    cand = np.array(sorted(free))
    dc = _line_distance(P[cand], P[z], w)
    roles["5"] = int(cand[np.argmin(dc)])
    margins["5"] = _ratio(dc)
    free.discard(roles["5"])

    # 7. 1 and R by proximity to the line 2-5, 1 the closer
    cand = np.array(sorted(free))
    d25 = _line_distance(P[cand], P[two], P[roles["5"]] - P[two])
    if len(cand) != 2 or d25[0] == d25[1]:
        raise RuleFailure("1 and R cannot be told apart by the line 2-5")
    one, r = (cand[0], cand[1]) if d25[0] < d25[1] else (cand[1], cand[0])
    roles["1"], roles["R"] = int(one), int(r)
    margins["1"] = _ratio(d25)
    return roles, margins, collinear_side, isolated_side


def derive_marker_rules(layout: MarkerLayout) -> MarkerRules | None:
    """Run the paper's program on the layout's plane coordinates to find which
    marker plays which role. None if the layout lacks the paper's structure
    (then identification uses the hypothesis search only)."""
    if len(layout) != len(PAPER_ROLES):
        return None
    Q = layout.plane_coordinates()
    try:
        roles, margins, cside, iside = run_rule_program(Q)
    except RuleFailure:
        return None
    return MarkerRules(roles, cside, iside, margins)


@lru_cache(maxsize=16)
def marker_rules(layout: MarkerLayout) -> MarkerRules | None:
    """`derive_marker_rules`, cached per layout."""
    return derive_marker_rules(layout)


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


def _projective_basis(P: np.ndarray) -> np.ndarray:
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


def _rotation_defect(H: np.ndarray) -> np.ndarray:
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
    area = 0.5 * _cross(nxt - Q, prv - Q)
    side2 = np.sum((nxt - Q) ** 2, axis=-1).max(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return area.min(axis=-1) / side2


def _convex_quads(P: np.ndarray, idx: np.ndarray, min_shape: float) -> tuple[np.ndarray, np.ndarray]:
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


_COMBOS: dict[int, np.ndarray] = {}


def _combos(n: int) -> np.ndarray:
    """All 4-subsets of range(n), (C(n, 4), 4)."""
    if n not in _COMBOS:
        _COMBOS[n] = np.array(list(itertools.combinations(range(n), 4)), dtype=np.int64).reshape(-1, 4)
    return _COMBOS[n]


@dataclass(frozen=True)
class _BasisSet:
    """Layout 4-subsets for the hypothesis search, with all four cyclic shifts."""

    quads: np.ndarray  # (B, 4) layout rows, positive cyclic order
    inv: np.ndarray  # (B * 4, 3, 3) inverse projective bases
    rows: np.ndarray  # (B * 4, 4) layout rows of each shifted basis

    @staticmethod
    def of(plane: np.ndarray, quads: np.ndarray) -> "_BasisSet":
        shifts = np.array([np.roll(np.arange(4), -k) for k in range(4)])
        rows = quads[:, shifts].reshape(-1, 4)
        return _BasisSet(quads, _inv3(_projective_basis(plane[rows])), rows)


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
class _LayoutModel:
    plane: np.ndarray  # (N, 2) metres
    plane3: np.ndarray  # (N, 3) metres, z = 0 (PnP object points)
    rules: MarkerRules | None
    bases: tuple[_BasisSet, ...]  # bases[c - 1]: any c hidden markers leave one quad visible
    complete: _BasisSet  # every usable convex 4-subset

    def basis(self, cover: int) -> _BasisSet:
        return self.bases[cover - 1] if cover <= len(self.bases) else self.complete


_CONVEX_EPS = 1e-6
"""Quad shapes below this are collinear within rounding."""


@lru_cache(maxsize=16)
def _layout_model(layout: MarkerLayout, budget: int, min_shape: float) -> _LayoutModel:
    plane = layout.plane_coordinates()
    n = len(plane)
    # every convex subset for the exhaustive stage (so that a uniqueness test
    # sees every rival), only well-conditioned ones for the covering stages
    quads, shape = _convex_quads(plane, _combos(n), _CONVEX_EPS)
    order = np.argsort(-shape, kind="stable")
    quads, shape = quads[order], shape[order]
    complete = _BasisSet.of(plane, quads)
    good = quads[shape >= min_shape]
    bases = tuple(_BasisSet.of(plane, _select_basis_quads(good, n, c, budget)) for c in range(1, max(n - 4, 0)))
    plane3 = np.concatenate([plane, np.zeros((n, 1))], axis=1)
    return _LayoutModel(plane, plane3, marker_rules(layout), bases, complete)


# -- identification ---------------------------------------------------------------------


def _normalise(points_px: np.ndarray, intr: Intrinsics | None) -> tuple[np.ndarray, float]:
    """Distorted pixels (n, 2) -> undistorted normalised camera coordinates and
    the pixel scale sqrt(fx fy); without intrinsics the pixels and scale 1."""
    if intr is None:
        return np.asarray(points_px, dtype=np.float64).reshape(-1, 2), 1.0
    uv = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
    scale = float(np.sqrt(intr.fx * intr.fy))
    if len(uv) == 0:
        return np.zeros((0, 2)), scale
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    return cv2.undistortPoints(uv, intr.K, intr.dist, None, None, None, crit).reshape(-1, 2), scale


_I3 = np.eye(3)


def _verify(model: _LayoutModel, m: np.ndarray, b: np.ndarray, X: np.ndarray, rigid: bool,
            eval_rows: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Residuals of labelled points X[b] (normalised / pixel units) under the
    best rigid pose of markers m (IPPE, camera in front, viewing the plane from
    its upper side), or under a homography when not `rigid`. With
    `eval_rows` = (markers, blobs), the pose is fitted on (m, b) and the
    residuals are those of `eval_rows`."""
    em, eb = (m, b) if eval_rows is None else eval_rows
    if not rigid:
        H = fit_homography(model.plane[m], X[b])
        return np.sqrt(np.sum((apply_homography(H, model.plane[em]) - X[eb]) ** 2, axis=1))
    obj = model.plane3[m]
    img = np.ascontiguousarray(X[b]).reshape(-1, 1, 2)
    try:
        n_sol, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, _I3, None, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return np.full(len(em), np.inf)
    best, best_fit = np.full(len(em), np.inf), np.inf
    for rvec, tvec in zip(rvecs[:n_sol], tvecs[:n_sol]):
        R, _ = cv2.Rodrigues(rvec)
        t = tvec.reshape(3)
        # in front of the camera, and seeing the plane from the side its +z normal points away from
        if t[2] <= 0 or R[:, 2] @ t <= 0:
            continue
        pc = obj @ R.T + t
        if np.any(pc[:, 2] <= 0):
            continue
        fit = float(np.sum((pc[:, :2] / pc[:, 2:] - X[b]) ** 2))
        if fit < best_fit:
            pe = model.plane3[em] @ R.T + t
            with np.errstate(divide="ignore", invalid="ignore"):
                best = np.sqrt(np.sum((pe[:, :2] / pe[:, 2:] - X[eb]) ** 2, axis=1))
            best, best_fit = np.where(np.isfinite(best), best, np.inf), fit
    return best


def _verified(model: _LayoutModel, m: np.ndarray, b: np.ndarray, X: np.ndarray, tol: float, rigid: bool,
              min_markers: int, conspicuous: float):
    """Accept a labelling: every residual within `tol`, and a point with a
    conspicuous residual (> conspicuous x tol) must also be predicted within
    `tol` by the pose of the others (a spurious blob in place of a hidden
    marker can pull the fit towards itself). Failing points are dropped, at
    most twice. Returns (m, b, residuals) or None."""
    for _ in range(3):
        if len(m) < min_markers:
            return None
        res = _verify(model, m, b, X, rigid)
        if res.max() > tol:
            worst = int(np.argmax(res))
            m, b = np.delete(m, worst), np.delete(b, worst)
            continue
        worst = int(np.argmax(res))
        if res[worst] <= conspicuous * tol or len(m) <= min_markers:
            return m, b, res
        others = np.arange(len(m)) != worst
        loo = _verify(model, m[others], b[others], X, rigid, (m[[worst]], b[[worst]]))
        if loo[0] <= tol:
            return m, b, res
        m, b = m[others], b[others]
    return None


def _accept(m, b, points_px, layout, rms_px, method) -> MarkerIdentification:
    m = np.asarray(m, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    order = np.argsort(m)
    m, b = m[order], b[order]
    return MarkerIdentification(ok=True, marker_index=m, blob_index=b,
                                points_px=np.asarray(points_px, dtype=np.float64)[b],
                                ids=tuple(layout.ids[r] for r in m), residual_px=float(rms_px), method=method)


def identify_markers(points_px: np.ndarray, layout: MarkerLayout, intrinsics: Intrinsics | None = None,
                     cfg: IdentificationConfig | None = None) -> MarkerIdentification:
    """Label detected marker blobs.

    - `points_px`: (n, 2) blob centroids, distorted pixel coordinates (u, v),
      most confident first (only the first `max_candidates` are searched).
    - `layout`: the marker layout (near-planar).
    - `intrinsics`: the IR camera's intrinsics and distortion. The points are
      undistorted, hypotheses must look like a rigid pose and labellings are
      verified by PnP. Without, points are taken as ideal pixels and
      labellings are verified by a homography.

    Returns a `MarkerIdentification`: ok with >= `min_markers` verified,
    unambiguous labels, or not ok with the reason.
    """
    cfg = cfg or IdentificationConfig()
    P = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(P) < cfg.min_markers:
        return _rejected(f"{len(P)} blobs, fewer than min_markers = {cfg.min_markers}")
    if len(layout) < cfg.min_markers:
        return _rejected(f"the layout has {len(layout)} markers, fewer than min_markers = {cfg.min_markers}")
    X, scale = _normalise(P, intrinsics)
    model = _layout_model(layout, cfg.basis_quadruples, cfg.min_quad_shape)
    tol = cfg.verify_tolerance_px / scale

    # 1. the paper's program, when every marker (and nothing else) was found
    if model.rules is not None and len(X) == len(layout):
        try:
            roles = run_rule_program(X, model.rules)[0]
        except RuleFailure:
            roles = None
        if roles is not None:
            m = np.array([model.rules.roles[r] for r in PAPER_ROLES])
            b = np.array([roles[r] for r in PAPER_ROLES])
            out = _verified(model, m, b, X, tol, intrinsics is not None, len(layout), cfg.conspicuous_fraction)
            if out is not None:
                return _accept(out[0], out[1], P, layout, np.sqrt(np.mean(out[2] ** 2)) * scale, "rules")

    # 2. the verified hypothesis search
    return _search(P, X, scale, layout, model, intrinsics is not None, cfg)


def _unique_match(pred: np.ndarray, X: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest blob (n) of each predicted marker (N, 2) within `tol`, one
    marker per blob (the closer wins): (marker rows, blob rows)."""
    d2 = np.sum((pred[:, None, :] - X[None]) ** 2, axis=-1)
    d2 = np.where(np.isfinite(d2), d2, np.inf)
    nb = np.argmin(d2, axis=1)
    dm = d2[np.arange(len(pred)), nb]
    m = np.nonzero(dm <= tol * tol)[0]
    b = nb[m]
    if len(np.unique(b)) < len(b):
        keep = np.ones(len(m), bool)
        for blob in np.unique(b):
            rows = np.nonzero(b == blob)[0]
            if len(rows) > 1:
                keep[rows[rows != rows[np.argmin(dm[m[rows]])]]] = False
        m, b = m[keep], b[keep]
    return m, b


def _refine(m: np.ndarray, b: np.ndarray, model: _LayoutModel, Xc: np.ndarray, tol: float, rigid: bool,
            cfg: IdentificationConfig):
    """Grow a hypothesis: fit a homography on its matches, re-match within
    `tol` (a few rounds), then verify (`_verified`).
    Returns (marker rows, blob rows, residuals) or None."""
    for _ in range(3):
        if len(m) < 4:
            return None
        H = fit_homography(model.plane[m], Xc[b])
        m2, b2 = _unique_match(apply_homography(H, model.plane), Xc, tol)
        if np.array_equal(m2, m) and np.array_equal(b2, b):
            break
        m, b = m2, b2
    return _verified(model, m, b, Xc, tol, rigid, cfg.min_markers, cfg.conspicuous_fraction)


def _search(P, X, scale, layout, model: _LayoutModel, rigid: bool, cfg: IdentificationConfig) -> MarkerIdentification:
    Xc = X[: cfg.max_candidates]
    n, N = len(Xc), len(model.plane)
    img_quads, _ = _convex_quads(Xc, _combos(n), cfg.min_quad_shape)
    if len(img_quads) == 0:
        return _rejected("no 4 blobs in convex position")
    if len(model.complete.rows) == 0:
        return _rejected("the layout has no 4 markers in convex position")
    search_tol, tol = cfg.search_tolerance_px / scale, cfg.verify_tolerance_px / scale
    max_cover = N - 4
    Bimg = _projective_basis(Xc[img_quads])  # (Q, 3, 3)

    # Escalating search. Cover c: the layout quads leave one fully visible
    # whenever at most c markers are hidden. Start from the hidden count the
    # blob count suggests; when the best labelling explains k markers, a
    # better one would have at most N - k - 1 hidden markers, and an equally
    # good rival N - k: search until that cover is done (rivals only matter
    # for k < unique_markers; with more points a rival is no longer credible).
    finals: dict[tuple, tuple[int, float, np.ndarray, np.ndarray]] = {}
    cover, done = int(np.clip(N - n, 1, max_cover)), 0
    while True:
        basis = model.basis(cover)
        if done and len(img_quads) * len(basis.rows) > cfg.max_hypotheses:
            break
        _search_stage(Bimg, basis, model, Xc, search_tol, tol, rigid, cfg, finals)
        done = cover
        k = max((f[0] for f in finals.values()), default=0)
        need = N - k if k < cfg.unique_markers else N - k - 1
        if need <= done or done >= max_cover:
            break
        cover = min(need, max_cover)
    if not finals:
        return _rejected(f"no labelling of >= {cfg.min_markers} markers verified")
    ranked = sorted(finals.values(), key=lambda f: (-f[0], f[1]))
    best = ranked[0]
    if best[0] < cfg.unique_markers and N - best[0] > done:
        return _rejected(f"{best[0]} markers labelled but rivals could not be ruled out "
                         f"(search capped at max_hypotheses = {cfg.max_hypotheses})")
    # few points: any verified rival is a credible alternative; more: only a
    # rival that explains the points about as well
    ratio = cfg.ambiguity_ratio if best[0] >= cfg.unique_markers else np.inf
    rivals = [f for f in ranked[1:] if f[0] == best[0] and f[1] < ratio * best[1]]
    if rivals:
        return _rejected(f"ambiguous: {len(rivals) + 1} labellings explain {best[0]} markers equally well")
    return _accept(best[2], best[3], P, layout, best[1] * scale, "search")


def _search_stage(Bimg, basis: _BasisSet, model: _LayoutModel, Xc, search_tol, tol, rigid, cfg, finals) -> None:
    """Score every (blob quad, layout quad, cyclic shift) homography; refine
    the best distinct ones into `finals` {labelling: (count, rms, m, b)}."""
    if len(basis.rows) == 0:
        return
    # H[q, h] = Bimg[q] @ inv[h], written out (faster than einsum for 3 x 3)
    A, Bi = Bimg[:, None, :, :, None], basis.inv[None, :, None, :, :]
    H = (A * Bi).sum(axis=3).reshape(-1, 3, 3)
    defect = np.zeros(len(H))
    if rigid:
        defect = _rotation_defect(H)
        keep = defect <= cfg.max_rotation_defect
        H, defect = H[keep], defect[keep]
    if len(H) == 0:
        return
    K, N, n = len(H), len(model.plane), len(Xc)
    pred = apply_homography(H, model.plane)  # (K, N, 2)
    flat = pred.reshape(-1, 2)
    d2 = (np.sum(flat * flat, axis=1)[:, None] - 2.0 * flat @ Xc.T + np.sum(Xc * Xc, axis=1)[None]).reshape(K, N, n)
    d2 = np.where(np.isfinite(d2), d2, np.inf)
    nb = np.argmin(d2, axis=2)
    dmin = np.take_along_axis(d2, nb[..., None], axis=2)[..., 0]
    inl = dmin <= search_tol * search_tol
    count = inl.sum(axis=1)
    cost = np.where(inl, dmin, 0.0).sum(axis=1) / np.maximum(count, 1)
    keys = np.where(inl, nb, -1)
    # most inliers first; among equals the most rigid-looking (with only the
    # four basis points as inliers, the rotation defect is the only evidence)
    order = np.lexsort((cost, defect, -count))
    order = order[count[order] >= cfg.min_markers]
    if len(order) == 0:
        return
    # distinct labellings, each row encoded as one integer (blob + 1 in base n + 1)
    if N * np.log2(n + 1) < 62:
        code = (keys[order] + 1) @ ((n + 1) ** np.arange(N, dtype=np.int64))
        _, first = np.unique(code, return_index=True)
    else:
        _, first = np.unique(keys[order], axis=0, return_index=True)
    labelled = [np.full(N, -1) for _ in finals]
    for arr, (_, _, m, b) in zip(labelled, finals.values()):
        arr[m] = b
    refined = 0
    best = max((f[0] for f in finals.values()), default=0)
    for k in order[np.sort(first)]:
        # candidates come by decreasing inlier count: stop when none can rival the best
        if refined >= cfg.max_refinements or count[k] + cfg.refine_slack < best:
            break
        key = keys[k]
        # a hypothesis that agrees with a verified labelling on all its inliers adds nothing
        if any(np.all((key < 0) | (key == arr)) for arr in labelled):
            continue
        refined += 1
        m, b = _unique_match(pred[k], Xc, search_tol)
        out = _refine(m, b, model, Xc, tol, rigid, cfg)
        if out is not None:
            m, b, res = out
            finals[tuple(zip(m.tolist(), b.tolist()))] = (len(m), float(np.sqrt(np.mean(res**2))), m, b)
            arr = np.full(N, -1)
            arr[m] = b
            labelled.append(arr)
            best = max(best, len(m))
