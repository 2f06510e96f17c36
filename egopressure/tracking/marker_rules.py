"""The paper's Algorithm "Identify Marker" (supplementary, "Details about
Active IR Marker"): which of 9 points is which marker, by geometric rules.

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

`egopressure.tracking.identify` runs the program on undistorted blob
centroids and verifies its labelling.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from egopressure.rig.markers import MarkerLayout

PAPER_ROLES: tuple[str, ...] = ("M", "0", "2", "4", "L", "3", "5", "1", "R")
"""The roles of the paper's program, in the order it assigns them."""
COLLINEAR_TOL = 1e-3
"""Deriving the rules from a layout: markers within this fraction of the
layout's diameter from the line M-0 count as aligned with it (positions are
exact there; in images the program takes the two closest instead)."""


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


def cross2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z components of the cross products of (..., 2) vectors: a_x b_y - a_y b_x, (...)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _line_distance(p: np.ndarray, a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance of points p (..., 2) from the line through a with direction d."""
    return np.abs(cross2d(d, p - a)) / max(float(np.linalg.norm(d)), 1e-300)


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
    side = np.sign(cross2d(P[j] - P[i], P[others] - P[i]))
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
    s = np.sign(cross2d(w, P[cand] - P[z]))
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
