"""Triangle-mesh utilities for the hand: topology, normals, volume, self-intersection.

Conventions: ``faces`` (F, 3) int vertex ids, counter-clockwise seen from
outside; vertices (V, 3) or batched (B, V, 3), metres. Topology helpers are
numpy; ``face_normals`` / ``vertex_normals`` are torch and differentiable (they
also accept numpy and then return numpy). ``self_intersections`` is a pure
numpy check (broad phase over triangle bounding boxes, exact
segment-triangle narrow phase); the fitting stage builds its differentiable
intersection penalty on top of the colliding pairs it returns.
"""

from __future__ import annotations

import numpy as np
import torch

# ----------------------------------------------------------------------------
# Topology


def directed_edges(faces: np.ndarray) -> np.ndarray:
    """(3F, 2) half-edges (a, b) of every face, in face order."""
    f = np.asarray(faces, dtype=np.int64)
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).reshape(3, -1, 2).transpose(1, 0, 2).reshape(-1, 2)


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """(E, 2) undirected edges (smaller id first), sorted lexicographically."""
    e = np.sort(directed_edges(faces), axis=1)
    return np.unique(e, axis=0)


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (E, 2) and how many faces use each (E,)."""
    e = np.sort(directed_edges(faces), axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    return edges, counts


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(K, 2) directed boundary half-edges (used by exactly one face), as oriented in it."""
    he = directed_edges(faces)
    key = np.sort(he, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return he[counts[inverse.ravel()] == 1]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops along the boundary, one (L,) array per loop.

    Each loop follows the boundary half-edges' direction. Raises ValueError if
    the boundary is not a set of simple loops (a vertex with two outgoing
    boundary edges).
    """
    nxt: dict[int, int] = {}
    for a, b in boundary_edges(faces):
        if int(a) in nxt:
            raise ValueError(f"vertex {int(a)} starts two boundary edges: boundary is not simple")
        nxt[int(a)] = int(b)
    loops = []
    seen: set[int] = set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        v = nxt[start]
        while v != start:
            if v in seen or v not in nxt:
                raise ValueError("boundary edges do not close into simple loops")
            loop.append(v)
            seen.add(v)
            v = nxt[v]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


def is_edge_manifold(faces: np.ndarray) -> bool:
    """True if every edge has 1 or 2 faces and no half-edge repeats (consistent orientation)."""
    _, counts = edge_face_counts(faces)
    if counts.max() > 2:
        return False
    he = directed_edges(faces)
    return np.unique(he, axis=0).shape[0] == he.shape[0]


def vertex_adjacency(faces: np.ndarray, num_vertices: int) -> list[np.ndarray]:
    """Neighbour ids of every vertex (list of (k_i,) arrays)."""
    nbrs: list[set[int]] = [set() for _ in range(num_vertices)]
    for a, b in unique_edges(faces):
        nbrs[a].add(int(b))
        nbrs[b].add(int(a))
    return [np.array(sorted(n), dtype=np.int64) for n in nbrs]


def cap_boundary_loops(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Close every boundary loop with a fan to its centroid.

    Returns vertices (V + L, 3) and faces (F + sum of loop lengths, 3); the
    caps follow the surface's orientation, so a consistently oriented surface
    stays consistently oriented.
    """
    v = [np.asarray(vertices, dtype=np.float64)]
    f = [np.asarray(faces, dtype=np.int64)]
    n = v[0].shape[0]
    for loop in boundary_loops(faces):
        v.append(v[0][loop].mean(axis=0, keepdims=True))
        a, b = loop, np.roll(loop, -1)
        # A boundary half-edge a->b lies in a face; the cap uses b->a.
        f.append(np.stack([b, a, np.full_like(a, n)], axis=1))
        n += 1
    return np.concatenate(v), np.concatenate(f)


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume (m^3) of a closed mesh; positive when faces are outward (CCW)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = v[np.asarray(faces)]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas (m^2), numpy."""
    t = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


# ----------------------------------------------------------------------------
# Normals (torch, differentiable)


def _as_torch(vertices, faces):
    is_np = not torch.is_tensor(vertices)
    v = torch.as_tensor(np.array(vertices, dtype=np.float64)) if is_np else vertices
    f = torch.as_tensor(np.array(faces), dtype=torch.long, device=v.device) if not torch.is_tensor(faces) \
        else faces.to(device=v.device, dtype=torch.long)
    return v, f, is_np


def face_normals(vertices, faces, normalize: bool = True):
    """Face normals (..., F, 3) of vertices (..., V, 3); area-weighted (2 x area) if not normalized."""
    v, f, is_np = _as_torch(vertices, faces)
    t = v[..., f, :]  # (..., F, 3, 3)
    n = torch.cross(t[..., 1, :] - t[..., 0, :], t[..., 2, :] - t[..., 0, :], dim=-1)
    if normalize:
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    return n.numpy() if is_np else n


def vertex_normals(vertices, faces):
    """Unit vertex normals (..., V, 3): area-weighted mean of the incident face normals.

    Differentiable in torch; numpy in, numpy out.
    """
    v, f, is_np = _as_torch(vertices, faces)
    fn = face_normals(v, f, normalize=False)  # (..., F, 3), 2 x area weighted
    dim = v.dim() - 2
    n = torch.zeros_like(v).index_add(dim, f[:, 0], fn).index_add(dim, f[:, 1], fn).index_add(dim, f[:, 2], fn)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    return n.numpy() if is_np else n


# ----------------------------------------------------------------------------
# Self-intersection (numpy)


def _box_overlap_pairs(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(P, 2) pairs i < j whose axis-aligned boxes overlap (sweep along x, then y/z test)."""
    order = np.argsort(lo[:, 0], kind="stable")
    lo_s, hi_s = lo[order], hi[order]
    # For sorted i, candidates are sorted j > i with lo_x[j] <= hi_x[i].
    end = np.searchsorted(lo_s[:, 0], hi_s[:, 0], side="right")
    counts = np.maximum(end - np.arange(len(order)) - 1, 0)
    i = np.repeat(np.arange(len(order)), counts)
    offs = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    j = i + 1 + offs
    keep = np.all((lo_s[j, 1:] <= hi_s[i, 1:]) & (lo_s[i, 1:] <= hi_s[j, 1:]), axis=1)
    pairs = np.stack([order[i[keep]], order[j[keep]]], axis=1)
    return np.sort(pairs, axis=1)


def _segments_hit_triangles(p0, p1, a, b, c, eps):
    """Vectorised Moller-Trumbore: does segment p0-p1 cross triangle abc's interior? (N,) bool."""
    d = p1 - p0
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p0 - a
    u = inv * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    v = inv * np.einsum("ij,ij->i", d, q)
    t = inv * np.einsum("ij,ij->i", e2, q)
    return ok & (u > eps) & (v > eps) & (u + v < 1 - eps) & (t > eps) & (t < 1 - eps)


def self_intersections(vertices: np.ndarray, faces: np.ndarray, eps: float = 1e-9,
                       candidates: np.ndarray | None = None, keep=None) -> np.ndarray:
    """(K, 2) pairs of face ids (i < j) whose triangles intersect.

    Pairs that share a vertex are excluded (adjacent triangles always touch).
    Broad phase: overlapping bounding boxes; narrow phase: an edge of one
    triangle crossing the other's interior (exact for non-coplanar triangles;
    exactly coplanar overlaps are not reported). ``eps`` is a relative
    tolerance on the barycentric / segment parameters. ``candidates`` (C,)
    face ids: only pairs among them are tested; ``keep``: a function of face
    pairs (P, 2) -> (P,) bool applied before the narrow phase (pairs it drops
    are never reported).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]
    if candidates is None:
        pairs = _box_overlap_pairs(tri.min(axis=1), tri.max(axis=1))
    else:
        candidates = np.asarray(candidates, np.int64)
        sub = tri[candidates]
        pairs = candidates[_box_overlap_pairs(sub.min(axis=1), sub.max(axis=1))] if len(candidates) > 1 \
            else np.zeros((0, 2), np.int64)
        pairs = np.sort(pairs, axis=1)
    if keep is not None and len(pairs):
        pairs = pairs[keep(pairs)]
    if len(pairs) == 0:
        return pairs.reshape(0, 2)
    fa, fb = f[pairs[:, 0]], f[pairs[:, 1]]
    share = (fa[:, :, None] == fb[:, None, :]).any(axis=(1, 2))
    pairs = pairs[~share]
    hit = np.zeros(len(pairs), dtype=bool)
    for first, second in ((0, 1), (1, 0)):
        ta, tb = tri[pairs[:, first]], tri[pairs[:, second]]
        for k in range(3):
            hit |= _segments_hit_triangles(ta[:, k], ta[:, (k + 1) % 3], tb[:, 0], tb[:, 1], tb[:, 2], eps)
    return pairs[hit]


def has_self_intersections(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True if any two non-adjacent triangles intersect."""
    return len(self_intersections(vertices, faces)) > 0


def mesh_graph_laplacian_smooth(values: np.ndarray, faces: np.ndarray, iterations: int, step: float = 0.5) -> np.ndarray:
    """Uniform-Laplacian smoothing of per-vertex values (V, ...) on the mesh graph.

    Each iteration moves every value ``step`` of the way to its neighbours'
    mean; row sums (e.g. of skinning weights) are preserved.
    """
    x = np.asarray(values, dtype=np.float64).copy()
    nbrs = vertex_adjacency(faces, x.shape[0])
    rows = np.repeat(np.arange(x.shape[0]), [len(n) for n in nbrs])
    cols = np.concatenate(nbrs)
    deg = np.bincount(rows, minlength=x.shape[0]).astype(np.float64)
    for _ in range(iterations):
        mean = np.zeros_like(x)
        np.add.at(mean, rows, x[cols])
        mean /= deg.reshape((-1,) + (1,) * (x.ndim - 1))
        x = (1 - step) * x + step * mean
    return x


__all__ = [
    "directed_edges", "unique_edges", "edge_face_counts", "boundary_edges", "boundary_loops",
    "is_edge_manifold", "vertex_adjacency", "cap_boundary_loops", "signed_volume", "face_areas",
    "face_normals", "vertex_normals", "self_intersections", "has_self_intersections",
    "mesh_graph_laplacian_smooth",
]
