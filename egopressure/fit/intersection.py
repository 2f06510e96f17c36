"""Mesh intersection loss L_insec (paper, "Annotation refinement";
supplementary "Geometry Objective" and "Depth Culling").

Two parts:

1. Detection (no gradient): colliding triangle pairs of each mesh, from a
   broad phase over the triangles' axis-aligned boxes (sweep and prune) and an
   exact edge-through-triangle narrow phase
   (`egopressure.hand.mesh.self_intersections`; the reference CUDA BVH has no
   CPU path). Triangles that share a vertex are never pairs; optionally pairs
   on the same or on parent/child skinning parts are skipped (`PartFilter`),
   as the skin folds there by construction.
2. Penalty (torch, differentiable): the conical distance field of Tzionas et
   al. Each triangle of a pair is in turn the receiver: a cone around the
   receiver's normal n (outward) through its circumcentre c, with its apex
   H = cone_height_factor x r outside the surface (r the circumradius), so
   that it passes through the circumcircle and widens into the mesh. An
   intruder vertex p at depth x = -(p - c).n > 0 and normalised axis distance
   a = |p - c + x n| / (r (1 + x / H)) < 1 costs ((1 - a) phi(x))^2 with
   phi(x) = x^2 / (2 s) for x < s and x - s / 2 beyond (quadratic near the
   surface, linear deep; s = sigma_mm). The cost grows with the depth and
   towards the axis, so its gradient pushes intruders back out through the
   receiver. Receiver geometry is held fixed within a term (both directions
   are summed, so both triangles move). Units: millimetres (loss in mm^2).

`pad_collision_loss` adds the pad's collision box: vertices inside the box
cost their squared depth below its top (mm^2), which stops the depth culling
from hiding a hand sunk into the pad.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from egopressure.hand.mesh import self_intersections
from egopressure.hand.model import HandModel

MM = 1000.0


class PartFilter:
    """Which triangle pairs to skip: each face's part is the skinning joint
    with the largest summed weight over its vertices; pairs whose parts are
    equal or parent/child are ignored."""

    def __init__(self, model: HandModel):
        w = np.asarray(model.weights)[np.asarray(model.faces)].sum(1)  # (F, J)
        self.part = w.argmax(1)
        parents = np.asarray(model.parents)
        j = len(parents)
        ignore = np.eye(j, dtype=bool)
        for c in range(1, j):
            ignore[c, parents[c]] = ignore[parents[c], c] = True
        self.ignore = ignore

        # For `candidates`: the faces of each part (sorted by part), and the pairs of parts that may collide.
        self.parts = np.unique(self.part)
        self._order = np.argsort(self.part, kind="stable")
        self._starts = np.searchsorted(self.part[self._order], self.parts)
        self._faces_of = np.split(self._order, self._starts[1:])
        pp = self.parts
        self._pairs = np.array([(a, b) for a in range(len(pp)) for b in range(a + 1, len(pp))
                                if not ignore[pp[a], pp[b]]], np.int64).reshape(-1, 2)

    def keep(self, pairs: np.ndarray) -> np.ndarray:
        """(K,) bool for face pairs (K, 2)."""
        if len(pairs) == 0:
            return np.zeros(0, dtype=bool)
        return ~self.ignore[self.part[pairs[:, 0]], self.part[pairs[:, 1]]]

    def candidates(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """The faces (ids) that can be in a kept colliding pair, from the faces'
        boxes lo, hi (F, 3): those whose box overlaps the intersection of its
        part's box with the box of a part it may collide with. Exact: two
        intersecting triangles of parts p, q have overlapping boxes, which lie
        in the box of p and that of q, so each overlaps their intersection."""
        lo_s, hi_s = lo[self._order], hi[self._order]
        plo = np.minimum.reduceat(lo_s, self._starts)  # (P, 3) per part
        phi = np.maximum.reduceat(hi_s, self._starts)
        a, b = self._pairs[:, 0], self._pairs[:, 1]
        ilo, ihi = np.maximum(plo[a], plo[b]), np.minimum(phi[a], phi[b])
        live = np.all(ilo <= ihi, axis=1)
        if not live.any():
            return np.zeros(0, np.int64)
        out = np.zeros(len(lo), bool)
        for pa, pb, l_, h_ in zip(a[live], b[live], ilo[live], ihi[live]):
            for p in (pa, pb):
                sel = self._faces_of[p]
                out[sel] |= np.all((lo[sel] <= h_) & (hi[sel] >= l_), axis=1)
        return np.nonzero(out)[0]


def detect_collisions(verts: Tensor | np.ndarray, faces: np.ndarray, part_filter: PartFilter | None = None) -> Tensor:
    """Colliding triangle pairs of every mesh: verts (B, V, 3) metres ->
    (P, 3) long rows (frame b, face i, face j), no gradient."""
    v = verts.detach().cpu().numpy() if torch.is_tensor(verts) else np.asarray(verts)
    rows = []
    f = np.asarray(faces, np.int64)
    for b in range(v.shape[0]):
        if part_filter is None:
            pairs = self_intersections(v[b], f)
        else:
            tri = v[b][f]
            cand = part_filter.candidates(tri.min(axis=1), tri.max(axis=1))
            pairs = self_intersections(v[b], f, candidates=cand, keep=part_filter.keep) if len(cand) > 1 \
                else np.zeros((0, 2), np.int64)
        if len(pairs):
            rows.append(np.concatenate([np.full((len(pairs), 1), b), pairs], 1))
    out = np.concatenate(rows, 0) if rows else np.zeros((0, 3), dtype=np.int64)
    device = verts.device if torch.is_tensor(verts) else None
    return torch.as_tensor(out, dtype=torch.long, device=device)


def _circumcircles(tri: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Circumcentre (..., 3), circumradius (...,) and unit normal (..., 3) of triangles (..., 3, 3)."""
    a, b, c = tri.unbind(-2)
    ab, ac = b - a, c - a
    n = torch.cross(ab, ac, dim=-1)
    n2 = n.square().sum(-1, keepdim=True).clamp_min(1e-30)
    centre = a + torch.cross(ab.square().sum(-1, keepdim=True) * ac - ac.square().sum(-1, keepdim=True) * ab,
                             n, dim=-1) / (2 * n2)
    radius = (centre - a).norm(dim=-1)
    return centre, radius, n / n2.sqrt()


def conical_penalty(points: Tensor, centre: Tensor, radius: Tensor, normal: Tensor, sigma_mm: float,
                    cone_height_factor: float) -> Tensor:
    """Penalty ((1 - a) phi(x))^2, mm^2, of points (P, N, 3) metres against the
    cones of P receiver triangles (centre (P, 3), radius (P,), unit outward
    normal (P, 3)); see the module docstring. Returns (P, N)."""
    rel = (points - centre[:, None]) * MM
    h = (rel * normal[:, None]).sum(-1)  # signed height along n, mm
    x = -h  # depth into the mesh
    r = radius[:, None] * MM
    height = cone_height_factor * r
    radial = (rel - h[..., None] * normal[:, None]).norm(dim=-1)
    cone_r = (r * (1.0 + x.clamp_min(0.0) / height)).clamp_min(1e-9)
    a = radial / cone_r
    s = sigma_mm
    phi = torch.where(x < s, x.square() / (2 * s), x - s / 2)
    inside = (x > 0) & (a < 1)
    return torch.where(inside, ((1.0 - a) * phi).square(), torch.zeros_like(x))


def mesh_intersection_loss(verts: Tensor, faces: Tensor, collisions: Tensor, sigma_mm: float = 0.5,
                           cone_height_factor: float = 2.0) -> Tensor:
    """L_insec per mesh, mm^2: verts (B, V, 3) metres, faces (F, 3) long,
    collisions (P, 3) rows (frame, face i, face j) from `detect_collisions`.
    Both faces of a pair act once as receiver and once as intruder.
    Returns (B,), 0 for a mesh without collisions."""
    out = verts.new_zeros(verts.shape[0])
    if collisions.numel() == 0:
        return out
    b, fi, fj = collisions.unbind(-1)
    tri_i = verts[b[:, None], faces[fi]]  # (P, 3, 3)
    tri_j = verts[b[:, None], faces[fj]]
    total = 0.0
    for recv, intr in ((tri_i, tri_j), (tri_j, tri_i)):
        with torch.no_grad():
            c, r, n = _circumcircles(recv)
        total = total + conical_penalty(intr, c, r, n, sigma_mm, cone_height_factor).sum(-1)
    return out.index_add(0, b, total)


def pad_collision_loss(verts: Tensor, box: tuple, tolerance_mm: float = 0.0) -> Tensor:
    """The pad's collision box: sum over vertices inside the box [min corner,
    max corner] (world metres, +z down) of their squared depth below its top
    face (z - z_min) beyond `tolerance_mm`, mm^2. verts (B, V, 3). Returns (B,).

    The tolerance lets the undisplaced mesh of the pose stage sink as far as
    soft tissue compresses (the shape stage's displacement flattens it)."""
    lo = verts.new_tensor(box[0])
    hi = verts.new_tensor(box[1])
    inside = ((verts >= lo) & (verts <= hi)).all(-1)
    depth = ((verts[..., 2] - lo[2]) * MM - tolerance_mm).clamp_min(0.0)
    return torch.where(inside, depth.square(), torch.zeros_like(depth)).sum(-1)


__all__ = ["PartFilter", "conical_penalty", "detect_collisions", "mesh_intersection_loss", "pad_collision_loss"]
