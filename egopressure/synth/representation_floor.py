"""The representation floor: how close the fitter's 778-vertex model can get to
the simulator's fine hand (`egopressure.synth.fine_hand`) at all.

`representation_floor(poses)` poses the fine hand with the driving parameters
(named articulations of `egopressure.hand.poses`, zero orientation and
translation, the given betas), then fits the fitter's model (full 45-D
articulation and global orientation and translation per frame, betas shared
by the frames) to those surfaces, started from the true driving parameters,
with Adam on the two-way squared surface distance:

- every fitted vertex to its nearest point of the fine surface (a dense,
  fixed set of points on every fine triangle, `surface_samples`), and
- every fine vertex to its nearest point of the fitted surface (the same
  kind of samples of the 778-vertex mesh, differentiable in the parameters),

nearest points recomputed at every step. The figures of the result are exact
point-to-triangle distances (`trimesh.proximity`), millimetres. No fit can
beat them: they measure the skeleton, skinning and surface differences
between the two hands, not the pipeline.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from egopressure.hand import poses as hand_poses
from egopressure.hand.lbs import HandLayer
from egopressure.hand.model import mirror_axis_angle
from egopressure.synth.fine_hand import FineHandRig, fine_hand

DEFAULT_POSES = ("flat", "index_point", "cupped", "fist")
"""Named articulations of the default floor (flat to flexed)."""


def surface_samples(n_per_side: int = 4) -> np.ndarray:
    """Barycentric weights (S, 3) of a regular grid of points on a triangle
    (`n_per_side` + 1 per side, corners included)."""
    n = n_per_side
    b = [(i / n, j / n, 1 - (i + j) / n) for i in range(n + 1) for j in range(n + 1 - i)]
    return np.asarray(b, np.float64)


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points (..., 3) to points p (..., 3) on the triangles (a, b, c) (..., 3 each), exact
    (Ericson, "Real-Time Collision Detection", 5.1.5: the Voronoi region of a vertex, an edge or the face)."""
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def ratio(num, den):
        return num / np.where(np.abs(den) > 1e-300, den, 1.0)

    den = va + vb + vc
    out = a + ratio(vb, den)[..., None] * ab + ratio(vc, den)[..., None] * ac  # the face's interior
    # The regions in reverse priority: a later one overrides an earlier one where both hold (on their borders).
    regions = (
        ((va <= 0) & (d4 >= d3) & (d5 >= d6), b + ratio(d4 - d3, (d4 - d3) + (d5 - d6))[..., None] * (c - b)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ratio(d2, d2 - d6)[..., None] * ac),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ratio(d1, d1 - d3)[..., None] * ab),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    )
    for mask, q in regions:
        out = np.where(mask[..., None], q, out)
    return out


def _surface_anchors(tri: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Points on every triangle of tri (F, 3, 3): a barycentric grid of ceil(longest edge / spacing) steps
    per side. Returns (anchors (A, 3), the triangle of each (A,), cover m): every point of the surface lies
    within `cover` of an anchor of its own triangle (the longest edge of a grid cell)."""
    edge = np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2).max(axis=1)
    n = np.clip(np.ceil(edge / spacing_m), 1, 64).astype(np.int64)
    pts, owner = [], []
    for k in np.unique(n):
        sel = np.flatnonzero(n == k)
        pts.append(np.einsum("sk,fkc->fsc", surface_samples(int(k)), tri[sel]).reshape(-1, 3))
        owner.append(np.repeat(sel, len(surface_samples(int(k)))))
    return np.concatenate(pts), np.concatenate(owner), float((edge / n).max())


def surface_distance_mm(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, spacing_m: float = 0.001,
                        candidates: int = 32) -> np.ndarray:
    """(N,) exact distance in mm from points (N, 3) m to the triangle mesh (vertices (V, 3) m, faces (F, 3)).

    The surface is sampled (`_surface_anchors`, about `spacing_m` apart, each
    sample knowing its triangle) into a KD-tree. A point is measured exactly
    (`closest_points_on_triangles`) against the triangles of its `candidates`
    nearest samples. That is its true distance d whenever d <= (distance to
    the farthest of those samples - the sampling's cover radius): every
    other triangle is then farther. Where this does not hold, the point is
    measured against the triangles of every sample within d + cover. Exact to
    rounding, and about 0.05 s for 778 points on the fine hand (faster than
    `trimesh.proximity.closest_point`, which is also off by up to ~0.03 mm
    there; tests/qa/test_fine_groundtruth.py checks against brute force)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]  # (F, 3, 3)
    if len(tri) == 0:
        raise ValueError("surface_distance_mm: the mesh has no faces")
    if len(p) == 0:
        return np.zeros(0)
    if not np.isfinite(tri).all():
        raise ValueError("surface_distance_mm: the mesh has non-finite vertices")
    anchors, owner, cover = _surface_anchors(tri, spacing_m)
    tree = cKDTree(anchors)
    k = min(candidates, len(anchors))
    da, ia = tree.query(p, k)
    da, ia = da.reshape(len(p), k), ia.reshape(len(p), k)
    t = tri[owner[ia]]  # (N, k, 3, 3)
    d = np.linalg.norm(closest_points_on_triangles(p[:, None], t[..., 0, :], t[..., 1, :], t[..., 2, :])
                       - p[:, None], axis=-1).min(axis=1)
    unsure = np.flatnonzero(d > da[:, -1] - cover) if k < len(anchors) else np.zeros(0, np.int64)
    if len(unsure):
        balls = tree.query_ball_point(p[unsure], d[unsure] + cover)
        row = np.repeat(unsure, [len(b) for b in balls])
        pair = np.unique(row * len(tri) + owner[np.concatenate([np.asarray(b, np.int64) for b in balls])])
        row, face = pair // len(tri), pair % len(tri)
        for a in range(0, len(row), 1 << 18):  # bounded memory
            r, f = row[a:a + (1 << 18)], face[a:a + (1 << 18)]
            q = closest_points_on_triangles(p[r], tri[f, 0], tri[f, 1], tri[f, 2])
            np.minimum.at(d, r, np.linalg.norm(q - p[r], axis=-1))
    return 1000.0 * d


@dataclass(frozen=True)
class FloorResult:
    """The representation floor (millimetres).

    - `mean_mm`: mean surface distance, the mean of the two directions below;
    - `fitted_to_true_mm`: mean distance of the fitted 778 vertices to the fine surface;
    - `true_to_fitted_mm`: mean distance of the fine vertices to the fitted surface;
    - `start_mean_mm`: the same two-way mean at the driving parameters (before the fit);
    - `per_frame_mm` (T,): two-way mean per frame; `poses`: their names;
    - `loss_curve`: the fit's loss (mean squared distance, mm^2) per step.
    """

    mean_mm: float
    fitted_to_true_mm: float
    true_to_fitted_mm: float
    start_mean_mm: float
    per_frame_mm: np.ndarray
    poses: tuple[str, ...]
    loss_curve: list[float] = field(default_factory=list)


def _two_way(fit_v: np.ndarray, faces778: np.ndarray, true_v: np.ndarray, faces_f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([surface_distance_mm(x, y, faces_f).mean() for x, y in zip(fit_v, true_v)])
    b = np.array([surface_distance_mm(y, x, faces778).mean() for x, y in zip(fit_v, true_v)])
    return a, b


def representation_floor(poses: tuple[str, ...] = DEFAULT_POSES, side: str = "right",
                         betas: np.ndarray | None = None, steps: int = 300, lr: float = 2e-3,
                         samples_per_side: int = 2, match_every: int = 4) -> FloorResult:
    """Fit the fitter's model to the fine hand in `poses` (see the module
    docstring). `betas` (10,) of both hands (None: zeros); `steps` Adam steps
    at learning rate `lr` (radians, metres and beta units alike); nearest
    points are matched again every `match_every` steps (and at the last)."""
    from egopressure.hand.synthetic import synthetic_hand

    if not poses:
        raise ValueError("representation_floor: poses is empty")
    if steps < 1:
        raise ValueError(f"representation_floor: steps must be >= 1, got {steps}")
    betas = np.zeros(10) if betas is None else np.asarray(betas, np.float64)
    model = synthetic_hand(side)
    hand = fine_hand(side)
    rig = FineHandRig(hand, betas)
    art = np.stack([hand_poses.named_pose(p) for p in poses])
    if side == "left":
        art = mirror_axis_angle(art)
    T = len(poses)
    full = np.concatenate([np.zeros((T, 3)), art], axis=1)
    true = rig.forward(full)
    faces_f = hand.faces
    bary_f = surface_samples(samples_per_side)
    trees = []
    for v in true.vertices:
        pts = np.einsum("sk,fkc->fsc", bary_f, v[faces_f]).reshape(-1, 3)
        trees.append((cKDTree(pts), pts))
    layer = HandLayer(model)
    faces778 = np.asarray(model.faces, np.int64)
    ft = torch.as_tensor(faces778)
    bary = torch.as_tensor(surface_samples(samples_per_side))
    dt = torch.float64
    p_orient = torch.zeros((T, 3), dtype=dt, requires_grad=True)
    p_art = torch.as_tensor(art.copy(), dtype=dt).requires_grad_(True)
    p_transl = torch.zeros((T, 3), dtype=dt, requires_grad=True)
    p_betas = torch.as_tensor(betas.copy(), dtype=dt).requires_grad_(True)
    opt = torch.optim.Adam([p_orient, p_art, p_transl, p_betas], lr=lr)
    true_t = torch.as_tensor(true.vertices)
    curve = []

    def forward():
        return layer(p_betas.expand(T, -1), full_pose=torch.cat([p_orient, p_art], 1), transl=p_transl).vertices

    with torch.no_grad():
        start_v = forward().numpy().copy()
    match = None
    for step in range(steps):
        opt.zero_grad()
        x = forward()  # (T, 778, 3)
        xs = torch.einsum("sk,tfkc->tfsc", bary, x[:, ft]).reshape(T, -1, 3)  # fitted surface samples
        if match is None or step % match_every == 0:
            xn, xsn = x.detach().numpy(), xs.detach().numpy()
            targets = torch.as_tensor(np.stack([trees[t][1][trees[t][0].query(xn[t])[1]] for t in range(T)]))
            nearest = torch.as_tensor(np.stack([cKDTree(xsn[t]).query(true.vertices[t])[1] for t in range(T)]))
            match = (targets, nearest)
        targets, nearest = match
        l1 = ((x - targets) ** 2).sum(-1).mean()
        l2 = ((true_t - torch.gather(xs, 1, nearest[..., None].expand(-1, -1, 3))) ** 2).sum(-1).mean()
        loss = 0.5e6 * (l1 + l2)  # mm^2
        loss.backward()
        opt.step()
        curve.append(float(loss.detach()))
    with torch.no_grad():
        fit_v = forward().numpy()
    a, b = _two_way(fit_v, faces778, true.vertices, faces_f)
    a0, b0 = _two_way(start_v, faces778, true.vertices, faces_f)
    per = 0.5 * (a + b)
    return FloorResult(float(per.mean()), float(a.mean()), float(b.mean()), float((0.5 * (a0 + b0)).mean()), per,
                       tuple(poses), curve)


__all__ = ["DEFAULT_POSES", "FloorResult", "closest_points_on_triangles", "representation_floor", "surface_distance_mm", "surface_samples"]
