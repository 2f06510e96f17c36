"""The loss terms of the annotation method, as plain differentiable torch
functions (paper, "Annotation refinement" and supplementary "Optimization
Objectives").

Render objective L_R (per view, supplementary eq. render_loss):

- `mask_iou_loss`: L_M = 1 - IoU(R_M, M_gt), dimensionless;
- `appearance_loss`: L_A = MSE(R_F, I_gt), colours in [0, 1];
- `depth_volumetric_iou_loss`: L_D = 1 - |min(R_D, D_gt)|_1 / |max(R_D, D_gt)|_1.

Geometry objective L_G (supplementary eq. geo_loss; `egopressure.fit.intersection`
has L_insec):

- `arap_loss`: mean over edges of | |e*| - |e_p| |, millimetres;
- `normal_consistency_loss`: mean 1 - cos between normals of faces sharing an edge;
- `laplacian_loss`: mean norm of the change of uniform-Laplacian coordinates, mm;
- `offset_loss`: mean squared displacement, mm^2.

Temporal continuity (supplementary eq. temp_con): `temporal_continuity_loss`,
mean norm of the joints' second differences over consecutive frames,
millimetres per frame^2.

Virtual render (main paper eq. virtual_render): `pressure_mse_loss` and
`contact_depth_loss` (see `egopressure.fit.shape_refinement`).

Every function reduces over the pixels / vertices / edges of one image or
mesh and keeps the leading (batch) dimensions, so that the callers can weight
views and frames and report per-frame values.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from egopressure.hand.mesh import face_normals, unique_edges

MM = 1000.0
"""Metres -> millimetres (geometry losses are in mm so that weights are O(1))."""
_EPS = 1e-8


def _check_same(name: str, a: Tensor, b: Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name}: rendered {tuple(a.shape)} and target {tuple(b.shape)} must have the same shape")


def mask_iou_loss(rendered: Tensor, target: Tensor) -> Tensor:
    """L_M = 1 - IoU(R_M, M_gt) per image.

    rendered: (..., H, W) soft silhouette in [0, 1]; target: (..., H, W) mask
    in [0, 1] (soft values allowed). IoU = sum(r t) / sum(r + t - r t).
    Returns (...). Where both images are empty the loss is 0."""
    _check_same("mask_iou_loss", rendered, target)
    inter = (rendered * target).sum((-2, -1))
    union = (rendered + target - rendered * target).sum((-2, -1))
    return torch.where(union > _EPS, 1.0 - inter / union.clamp_min(_EPS), torch.zeros_like(union))


def appearance_loss(rendered: Tensor, target: Tensor) -> Tensor:
    """L_A = MSE(R_F, I_gt) per image: rendered (..., H, W, C) and the masked
    image target (..., H, W, C), colours in [0, 1]. Returns (...)."""
    _check_same("appearance_loss", rendered, target)
    return (rendered - target).square().mean((-3, -2, -1))


def depth_volumetric_iou_loss(rendered: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """L_D = 1 - sum(min(R_D, D_gt)) / sum(max(R_D, D_gt)) per image.

    rendered: (..., H, W) rendered depth, metres, 0 where nothing is drawn;
    target: (..., H, W) the masked measured depth D_gt = D_in x M_gt, metres,
    0 outside the mask; valid: (..., H, W) bool, the pixels that take part
    (None: all). Callers exclude the depth sensor's holes inside the mask
    (no measurement is not zero depth). Returns (...); 0 where both are empty."""
    _check_same("depth_volumetric_iou_loss", rendered, target)
    r, t = rendered.clamp_min(0.0), target.clamp_min(0.0)
    if valid is not None:
        v = valid.to(r.dtype)
        r, t = r * v, t * v
    num = torch.minimum(r, t).sum((-2, -1))
    den = torch.maximum(r, t).sum((-2, -1))
    return torch.where(den > _EPS, 1.0 - num / den.clamp_min(_EPS), torch.zeros_like(den))


def temporal_continuity_loss(joints: Tensor, context: Tensor | None = None, frames=None, context_frames=None,
                              max_gap: int = 1) -> Tensor:
    """L_temp = 1/(B-2) sum_i || J_{i+2} - 2 J_{i+1} + J_i ||_2, millimetres per frame^2.

    joints: (B, J, 3) metres; context: (C, J, 3) metres, fixed frames just
    before the batch (e.g. the previous batch's last two), prepended so that
    batches join smoothly. The norm is over all J x 3 coordinates of a frame.

    frames (B,) and context_frames (C,): timeline indices (None: consecutive).
    The paper's term is over *consecutive* captures; with indices, a triplet
    takes part only where both of its gaps are at most `max_gap` frames, and
    its second difference is taken over the uneven spacing (h1, h2):
    2 / (h1 + h2) ((J2 - J1) / h2 - (J1 - J0) / h1), which is the formula
    above for h1 = h2 = 1. So a strided subset (β-calibration) or a frame
    left out of a batch does not count its skipped motion as acceleration.
    Returns a scalar: the mean over the counted triplets (0 if none)."""
    if joints.ndim != 3 or joints.shape[-1] != 3:
        raise ValueError(f"temporal_continuity_loss: joints must be (B, J, 3), got {tuple(joints.shape)}")
    has_ctx = context is not None and len(context) > 0
    seq = torch.cat([context.to(joints), joints], 0) if has_ctx else joints
    if seq.shape[0] < 3:
        return joints.new_zeros(())
    if frames is None:
        acc = seq[2:] - 2 * seq[1:-1] + seq[:-2]
    else:
        idx = np.asarray(frames, dtype=np.float64).reshape(-1)
        if len(idx) != joints.shape[0]:
            raise ValueError(f"temporal_continuity_loss: {len(idx)} frame indices for {joints.shape[0]} frames")
        if has_ctx:
            if context_frames is None:
                raise ValueError("temporal_continuity_loss: context_frames are needed with frames and a context")
            idx = np.concatenate([np.asarray(context_frames, dtype=np.float64).reshape(-1), idx])
        h = np.diff(idx)
        if np.any(h <= 0):
            raise ValueError(f"temporal_continuity_loss: frame indices must increase, got {idx.tolist()}")
        h1, h2 = h[:-1], h[1:]
        keep = np.flatnonzero((h1 <= max_gap) & (h2 <= max_gap))
        if len(keep) == 0:
            return joints.new_zeros(())
        a1 = joints.new_tensor(1.0 / h1[keep])[:, None, None]
        a2 = joints.new_tensor(1.0 / h2[keep])[:, None, None]
        c = joints.new_tensor(2.0 / (h1[keep] + h2[keep]))[:, None, None]
        k = torch.as_tensor(keep, device=joints.device)
        acc = c * ((seq[k + 2] - seq[k + 1]) * a2 - (seq[k + 1] - seq[k]) * a1)
    acc = acc * MM
    return (acc.square().sum((-2, -1)) + _EPS).sqrt().mean()


# -- geometry -------------------------------------------------------------------


@dataclass(frozen=True)
class MeshTopology:
    """Index structures of a fixed triangle mesh (V vertices, F faces).

    edges (E, 2): undirected edges; face_pairs (P, 2): faces sharing an edge;
    neighbors (V, D) long, padded with the vertex itself; neighbor_mask (V, D)
    float, 1 for real neighbours; degree (V,) float."""

    faces: Tensor
    edges: Tensor
    face_pairs: Tensor
    neighbors: Tensor
    neighbor_mask: Tensor
    degree: Tensor

    @staticmethod
    def from_faces(faces: np.ndarray, num_vertices: int, device=None) -> "MeshTopology":
        return _topology(np.asarray(faces, dtype=np.int64).tobytes(), len(faces), num_vertices, str(device or "cpu"))

    def to(self, device) -> "MeshTopology":
        return MeshTopology(*(getattr(self, f).to(device) for f in
                              ("faces", "edges", "face_pairs", "neighbors", "neighbor_mask", "degree")))


@lru_cache(maxsize=8)
def _topology(faces_bytes: bytes, n_faces: int, num_vertices: int, device: str) -> MeshTopology:
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(n_faces, 3)
    edges = unique_edges(faces)
    # Faces sharing an edge: sort half-edges by their undirected key.
    he = np.sort(np.stack([faces, np.roll(faces, -1, axis=1)], -1).reshape(-1, 2), axis=1)
    code = he[:, 0] * num_vertices + he[:, 1]
    order = np.argsort(code, kind="stable")
    same = np.flatnonzero(code[order][1:] == code[order][:-1])
    pairs = np.stack([order[same] // 3, order[same + 1] // 3], 1)
    nbrs: list[list[int]] = [[] for _ in range(num_vertices)]
    for a, b in edges:
        nbrs[a].append(int(b))
        nbrs[b].append(int(a))
    d = max(len(n) for n in nbrs)
    nb = np.array([n + [i] * (d - len(n)) for i, n in enumerate(nbrs)], dtype=np.int64)
    mask = np.array([[1.0] * len(n) + [0.0] * (d - len(n)) for n in nbrs])
    dev = torch.device(device)
    return MeshTopology(
        faces=torch.as_tensor(faces.copy(), device=dev),
        edges=torch.as_tensor(edges, device=dev),
        face_pairs=torch.as_tensor(pairs, device=dev),
        neighbors=torch.as_tensor(nb, device=dev),
        neighbor_mask=torch.as_tensor(mask, dtype=torch.float32, device=dev),
        degree=torch.as_tensor(mask.sum(1), dtype=torch.float32, device=dev),
    )


def arap_loss(verts: Tensor, ref_verts: Tensor, edges: Tensor) -> Tensor:
    """L_arap = 1/|E| sum_e | |e*| - |e_p| |, millimetres (paper eq. arap).

    verts: (B, V, 3) the refined mesh M*, metres; ref_verts: (B, V, 3) the mesh
    from the end of pose optimization (without displacement); edges: (E, 2).
    Returns (B,)."""
    if verts.shape != ref_verts.shape:
        raise ValueError(f"arap_loss: verts {tuple(verts.shape)} and ref_verts {tuple(ref_verts.shape)} differ")
    a, b = edges[:, 0], edges[:, 1]
    length = (verts[:, a] - verts[:, b]).norm(dim=-1)
    ref = (ref_verts[:, a] - ref_verts[:, b]).norm(dim=-1)
    return (length - ref).abs().mean(-1) * MM


def normal_consistency_loss(verts: Tensor, faces: Tensor, face_pairs: Tensor) -> Tensor:
    """L_n: mean over pairs of faces sharing an edge of 1 - cos(n_f, n_g)
    (dimensionless, 0 for a plane). verts (B, V, 3); faces (F, 3); face_pairs
    (P, 2). Returns (B,)."""
    n = face_normals(verts, faces)  # (B, F, 3)
    cos = (n[:, face_pairs[:, 0]] * n[:, face_pairs[:, 1]]).sum(-1)
    return (1.0 - cos).mean(-1)


def laplacian_coordinates(verts: Tensor, topo: MeshTopology) -> Tensor:
    """Uniform-Laplacian coordinates v_i - mean(neighbours of i), (B, V, 3) metres."""
    nb = verts[:, topo.neighbors]  # (B, V, D, 3)
    w = topo.neighbor_mask.to(verts.dtype)
    mean = (nb * w[None, :, :, None]).sum(2) / topo.degree.to(verts.dtype)[None, :, None]
    return verts - mean


def laplacian_loss(verts: Tensor, topo: MeshTopology, ref_verts: Tensor | None = None) -> Tensor:
    """L_lap: mean over vertices of the norm of the uniform-Laplacian
    coordinates, millimetres; with `ref_verts` (the pose-stage mesh) the norm
    of their change, so that the refinement smooths the displacement and not
    the hand's own curvature. verts (B, V, 3) metres. Returns (B,)."""
    lap = laplacian_coordinates(verts, topo)
    if ref_verts is not None:
        lap = lap - laplacian_coordinates(ref_verts, topo)
    return ((lap * MM).square().sum(-1) + _EPS).sqrt().mean(-1)


def offset_loss(displacement: Tensor) -> Tensor:
    """L_offset = mean ||D_vert||^2 over vertices, mm^2. displacement (B, V)
    or (B, V, 1) metres along the normals. Returns (B,)."""
    d = displacement.reshape(displacement.shape[0], -1)
    return (d * MM).square().mean(-1)


# -- virtual render -------------------------------------------------------------------


def pressure_mse_loss(rendered: Tensor, measured: Tensor) -> Tensor:
    """MSE(R_P, P_gt) per pad frame: rendered and measured pressure (B, H, W)
    in the same unit (the caller's pressure scale). Returns (B,)."""
    _check_same("pressure_mse_loss", rendered, measured)
    return (rendered - measured).square().mean((-2, -1))


def contact_depth_loss(rendered_depth: Tensor, covered: Tensor, contact: Tensor) -> Tensor:
    """| 1[P_gt > 0] x (R_D[z] - Z_v2p) |_1 per pad frame, millimetres, as a
    mean over the contact cells (0 without contact).

    rendered_depth: (B, H, W) height of the hand's lowest surface above the
    pad seen by the virtual camera, metres (Z_v2p = 0: the camera plane is the
    sensing surface); covered: (B, H, W) bool, the hand is drawn there;
    contact: (B, H, W) bool, measured pressure above the contact threshold.
    Cells where nothing is drawn cannot pull (no depth) and are left out."""
    m = (contact & covered).to(rendered_depth.dtype)
    n = contact.to(rendered_depth.dtype).sum((-2, -1))
    s = (rendered_depth.abs() * MM * m).sum((-2, -1))
    return torch.where(n > 0, s / n.clamp_min(1.0), torch.zeros_like(s))


__all__ = [
    "MM", "MeshTopology", "appearance_loss", "arap_loss", "contact_depth_loss", "depth_volumetric_iou_loss",
    "laplacian_coordinates", "laplacian_loss", "mask_iou_loss", "normal_consistency_loss", "offset_loss",
    "pressure_mse_loss", "temporal_continuity_loss",
]
