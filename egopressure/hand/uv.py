"""Scatter per-vertex features into a UV map (PressureFormer's "map onto a UV
feature map using the UV coordinates of the MANO model").

The UV triangles are rasterized once in UV space (numpy, at construction): for
every texel centre, the UV face that contains it and its barycentric weights,
turned into three vertex indices and three weights per texel. The scatter is
then a differentiable interpolation of vertex features per texel,
sum_k w_k * f[v_k], zero on texels no UV triangle covers.

UV convention: uv coordinates in [0, 1], u along the columns, v up (OBJ `vt`,
origin at the bottom-left; FORMATS.md: "v origin at the bottom"). Texel (row r,
column c) of an S x S map has its centre at u = (c + 0.5) / S,
v = 1 - (r + 0.5) / S; `v_origin="top"` drops the flip.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class UVLayout:
    """A mesh's UV layout.

    Fields:
        uv_coords: (T, 2) float uv coordinates in [0, 1] (OBJ `vt`).
        uv_faces: (F, 3) int, per face the indices into `uv_coords`.
        faces: (F, 3) int, per face the indices into the mesh vertices (the
            same faces in the same order; a seam vertex has several uvs).
        num_vertices: V, 778 for MANO.
    """

    uv_coords: np.ndarray
    uv_faces: np.ndarray
    faces: np.ndarray
    num_vertices: int

    @classmethod
    def from_per_vertex_uv(cls, vertex_uv, faces) -> "UVLayout":
        """A layout with one uv per vertex: (V, 2) uvs and (F, 3) faces."""
        vertex_uv = np.asarray(vertex_uv, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        return cls(vertex_uv, faces, faces, len(vertex_uv))

    def __post_init__(self) -> None:
        uv, uf, f = np.asarray(self.uv_coords), np.asarray(self.uv_faces), np.asarray(self.faces)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"UVLayout.uv_coords: expected (T, 2), got {uv.shape}")
        if uf.ndim != 2 or uf.shape[1] != 3 or f.shape != uf.shape:
            raise ValueError(f"UVLayout.uv_faces {uf.shape} and faces {f.shape}: expected equal (F, 3)")
        if uf.size and (uf.min() < 0 or uf.max() >= len(uv)):
            raise ValueError("UVLayout.uv_faces: index outside uv_coords")
        if f.size and (f.min() < 0 or f.max() >= self.num_vertices):
            raise ValueError("UVLayout.faces: index outside the vertices")


def synthetic_uv_layout(num_vertices: int = 778, margin: float = 0.02) -> UVLayout:
    """A stand-in UV layout with MANO's vertex count for tests and benchmarks
    (the MANO UV file is licensed and cannot ship): `num_vertices` points on a
    near-square grid in [margin, 1 - margin]^2, Delaunay-triangulated, one uv
    per vertex. Not the MANO layout."""
    from scipy.spatial import Delaunay

    side = int(np.ceil(np.sqrt(num_vertices)))
    g = np.linspace(margin, 1.0 - margin, side)
    uu, vv = np.meshgrid(g, g)
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)[:num_vertices]
    faces = Delaunay(uv).simplices.astype(np.int64)
    return UVLayout.from_per_vertex_uv(uv, faces)


def texel_centers_uv(size: int, v_origin: Literal["bottom", "top"] = "bottom") -> np.ndarray:
    """(S, S, 2) uv of every texel centre (see the module docstring)."""
    c = (np.arange(size) + 0.5) / size
    u = np.broadcast_to(c[None, :], (size, size))
    v = np.broadcast_to((1.0 - c if v_origin == "bottom" else c)[:, None], (size, size))
    return np.stack([u, v], axis=-1)


def rasterize_uv_layout(layout: UVLayout, size: int = 224, v_origin: Literal["bottom", "top"] = "bottom",
                        eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rasterize the UV triangles at texel centres.

    Returns:
        texel_face: (S, S) int64 UV face covering the texel centre, -1 = none
            (where faces overlap, the lower face index wins).
        texel_bary: (S, S, 3) float64 barycentric weights of that face's
            corners (0 where no face).
        valid: (S, S) bool, texel covered.
    """
    if v_origin not in ("bottom", "top"):
        raise ValueError(f"v_origin: expected 'bottom' or 'top', got {v_origin!r}")
    uv = np.asarray(layout.uv_coords, dtype=np.float64)
    # uv -> continuous texel coordinates (x = column, y = row), centres at +0.5
    px = np.empty_like(uv)
    px[:, 0] = uv[:, 0] * size
    px[:, 1] = (1.0 - uv[:, 1]) * size if v_origin == "bottom" else uv[:, 1] * size
    texel_face = np.full((size, size), -1, dtype=np.int64)
    texel_bary = np.zeros((size, size, 3), dtype=np.float64)
    tri = px[np.asarray(layout.uv_faces)]  # (F, 3, 2)
    for f in range(len(tri) - 1, -1, -1):  # reverse: the lowest face index is written last
        a, b, c = tri[f]
        den = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if abs(den) < eps:
            continue  # degenerate in UV
        lo = np.floor(np.minimum(np.minimum(a, b), c) - 0.5).astype(int)
        hi = np.ceil(np.maximum(np.maximum(a, b), c) - 0.5).astype(int)
        c0, r0 = max(lo[0], 0), max(lo[1], 0)
        c1, r1 = min(hi[0], size - 1), min(hi[1], size - 1)
        if c1 < c0 or r1 < r0:
            continue
        xs = np.arange(c0, c1 + 1) + 0.5
        ys = np.arange(r0, r1 + 1) + 0.5
        X, Y = np.meshgrid(xs, ys)
        w0 = ((b[1] - c[1]) * (X - c[0]) + (c[0] - b[0]) * (Y - c[1])) / den
        w1 = ((c[1] - a[1]) * (X - c[0]) + (a[0] - c[0]) * (Y - c[1])) / den
        w2 = 1.0 - w0 - w1
        inside = (w0 >= -1e-7) & (w1 >= -1e-7) & (w2 >= -1e-7)
        if not inside.any():
            continue
        rr, cc = np.nonzero(inside)
        texel_face[r0 + rr, c0 + cc] = f
        w = np.clip(np.stack([w0[rr, cc], w1[rr, cc], w2[rr, cc]], axis=-1), 0.0, None)
        texel_bary[r0 + rr, c0 + cc] = w / w.sum(-1, keepdims=True)
    return texel_face, texel_bary, texel_face >= 0


class UVScatter(nn.Module):
    """Differentiable scatter of per-vertex features into an S x S UV map.

    The texel -> (3 vertices, 3 weights) tables are buffers (saved with the
    model, so a checkpoint carries the layout it was trained with).

    Args:
        layout: the mesh's UV layout.
        size: S, texels per side (224 as the release's UV pressure maps).
        v_origin: "bottom" (OBJ vt) or "top".
    """

    def __init__(self, layout: UVLayout, size: int = 224, v_origin: Literal["bottom", "top"] = "bottom") -> None:
        super().__init__()
        face, bary, valid = rasterize_uv_layout(layout, size, v_origin)
        faces = np.asarray(layout.faces, dtype=np.int64)
        verts = np.where(valid[..., None], faces[np.maximum(face, 0)], 0)  # (S, S, 3)
        self.size = size
        self.num_vertices = int(layout.num_vertices)
        self.register_buffer("texel_vertices", torch.from_numpy(verts.reshape(-1, 3)).long())
        self.register_buffer("texel_weights", torch.from_numpy(bary.reshape(-1, 3)).float())
        self.register_buffer("valid_texels", torch.from_numpy(valid))

    def forward(self, vertex_features: Tensor) -> Tensor:
        """(B, V, D) per-vertex features -> (B, D, S, S) UV feature map (zero
        on texels that no UV triangle covers)."""
        if vertex_features.dim() != 3 or vertex_features.shape[1] != self.num_vertices:
            raise ValueError(f"vertex_features: expected (B, {self.num_vertices}, D), "
                             f"got {tuple(vertex_features.shape)}")
        w = self.texel_weights.to(vertex_features.dtype)
        out = None
        for k in range(3):  # three gathers keep memory at (B, S*S, D)
            term = vertex_features[:, self.texel_vertices[:, k]] * w[None, :, k, None]
            out = term if out is None else out + term
        b, d = vertex_features.shape[0], vertex_features.shape[2]
        return out.transpose(1, 2).reshape(b, d, self.size, self.size)
