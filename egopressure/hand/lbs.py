"""Differentiable, batched MANO forward (linear blend skinning) in torch.

``HandLayer(model)(betas, full_pose=..., transl=..., displacement=...)`` or
``HandLayer(model)(betas, global_orient=..., pca=..., ...)`` returns a
``HandOutput``. The model's arrays are converted once per (device, dtype) and
cached; the dtype and device of every output follow ``betas``.

The forward is standard MANO LBS exactly as smplx computes it:

1. shape blend: ``v_shaped = v_template + shapedirs . betas``;
2. joint regression: ``J = J_regressor @ v_shaped``;
3. pose blend: ``v_posed = v_shaped + posedirs . vec(R_j - I)`` over the 15
   non-root joints;
4. rigid transforms along the kinematic tree, each joint rotating about its
   rest position;
5. skinning: ``v = sum_j w_j G_j v_posed`` with the transforms relative to the
   rest joints;

then ``vertices = v + transl + displacement * normals(v)`` where the normals are
those of the undisplaced posed mesh. The full pose is axis-angle (B, 48),
global orientation first, flat-hand convention (``hands_mean`` is not added);
with PCA, ``full_pose = [global_orient, pca @ hands_components[:n]]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from egopressure.hand import anatomy
from egopressure.hand.mesh import vertex_normals
from egopressure.hand.model import HandModel


@dataclass(frozen=True)
class HandOutput:
    """Result of the hand forward (B = batch size, metres, radians).

    - ``vertices`` (B, 778, 3): LBS(betas, full_pose) + transl + displacement * normals;
    - ``joints`` (B, 16, 3): posed skinning joints + transl, MANO native order;
    - ``keypoints`` (B, 21, 3): release order (0 wrist; 1-4 thumb; 5-8 index;
      9-12 middle; 13-16 ring; 17-20 pinky, base -> tip), the tips taken from
      ``vertices`` (so displacement moves them);
    - ``normals`` (B, 778, 3): unit vertex normals of the undisplaced posed mesh
      (the directions the displacement acts along);
    - ``full_pose`` (B, 48): the axis-angle pose used (PCA expanded).
    """

    vertices: Tensor
    joints: Tensor
    keypoints: Tensor
    normals: Tensor
    full_pose: Tensor


@dataclass(frozen=True)
class HandTensors:
    """A HandModel's arrays as torch tensors on one device and dtype (see ``HandModel``).

    ``posedirs`` is stored MANO-style flattened: (135, V * 3).
    """

    v_template: Tensor
    shapedirs: Tensor
    posedirs: Tensor
    J_regressor: Tensor
    weights: Tensor
    parents: Tensor
    faces: Tensor
    hands_components: Tensor
    tip_vertex_ids: Tensor
    keypoint_index: Tensor
    levels: tuple = ()
    """((joint ids, parent ids), ...) per depth of the tree: one batched matmul each."""

    @classmethod
    def from_model(cls, model: HandModel, device=None, dtype=torch.float32) -> "HandTensors":
        # np.array copies: the model's arrays are read-only.
        def f(a):
            return torch.as_tensor(np.array(a), dtype=dtype, device=device)

        def i(a):
            return torch.as_tensor(np.array(a), dtype=torch.long, device=device)

        v = model.num_vertices
        return cls(
            v_template=f(model.v_template),
            shapedirs=f(model.shapedirs),
            posedirs=f(model.posedirs.reshape(v * 3, -1).T),
            J_regressor=f(model.J_regressor),
            weights=f(model.weights),
            parents=i(model.parents),
            faces=i(model.faces),
            hands_components=f(model.hands_components),
            tip_vertex_ids=i(model.tip_vertex_ids),
            keypoint_index=i(anatomy.KEYPOINT_ORDER),
            levels=tuple((i(lv), i(model.parents[lv])) for lv in _tree_levels(np.asarray(model.parents))),
        )


def batch_rodrigues(rot_vecs: Tensor) -> Tensor:
    """Axis-angle (N, 3) rad -> rotation matrices (N, 3, 3).

    Smooth at zero (Taylor expansion below 1e-4 rad), so gradients are finite
    for the flat hand.
    """
    theta2 = (rot_vecs * rot_vecs).sum(dim=-1, keepdim=True)
    small = theta2 < 1e-8
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / safe2)
    rx, ry, rz = rot_vecs.unbind(-1)
    zero = torch.zeros_like(rx)
    k = torch.stack([zero, -rz, ry, rz, zero, -rx, -ry, rx, zero], dim=-1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=rot_vecs.dtype, device=rot_vecs.device)
    return eye + a.unsqueeze(-1) * k + b.unsqueeze(-1) * (k @ k)


def _tree_levels(parents: np.ndarray) -> list[np.ndarray]:
    """Joint ids grouped by depth (root excluded), so each level is one batched matmul."""
    depth = np.zeros(len(parents), dtype=np.int64)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    return [np.nonzero(depth == d)[0] for d in range(1, depth.max() + 1)]


def batch_rigid_transform(rot_mats: Tensor, joints: Tensor, parents: Tensor,
                          levels: tuple | None = None) -> tuple[Tensor, Tensor]:
    """Forward kinematics along the tree.

    rot_mats (B, J, 3, 3) local rotations, joints (B, J, 3) rest joints,
    parents (J,) with -1 at the root; ``levels`` (from ``HandTensors``) saves
    recomputing the tree's depth levels. Returns posed joints (B, J, 3) and the
    transforms relative to the rest pose (B, J, 3, 4) (``G_j`` with the rest
    joint subtracted, smplx's ``rel_transforms`` without the constant last row).
    """
    if levels is None:
        par = parents.detach().cpu().numpy()
        dev = joints.device
        levels = tuple((torch.as_tensor(lv, device=dev), torch.as_tensor(par[lv], device=dev))
                       for lv in _tree_levels(par))
    rel = joints.clone()
    for lv, pv in levels:
        rel[:, lv] = joints[:, lv] - joints[:, pv]
    top = torch.cat([rot_mats, rel.unsqueeze(-1)], dim=-1)  # (B, J, 3, 4)
    bottom = top.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*top.shape[:2], 1, 4)
    local = torch.cat([top, bottom], dim=-2)  # (B, J, 4, 4)
    glob = local  # the root's global transform is its local one
    for lv, pv in levels:
        glob = glob.index_copy(1, lv, glob.index_select(1, pv) @ local.index_select(1, lv))
    rot, posed = glob[..., :3, :3], glob[..., :3, 3]
    offset = (rot @ joints.unsqueeze(-1)).squeeze(-1)
    return posed, torch.cat([rot, (posed - offset).unsqueeze(-1)], dim=-1)


def lbs(betas: Tensor, full_pose: Tensor, t: HandTensors) -> tuple[Tensor, Tensor]:
    """MANO linear blend skinning: betas (B, 10), full_pose (B, 48) -> vertices (B, V, 3), joints (B, 16, 3).

    No translation, no displacement; identical in maths to ``smplx.lbs.lbs``.
    """
    bsz = betas.shape[0]
    nv = t.v_template.shape[0]
    v_shaped = t.v_template + (betas @ t.shapedirs.view(nv * 3, -1).T).view(bsz, nv, 3)
    joints = t.J_regressor @ v_shaped
    rot = batch_rodrigues(full_pose.reshape(-1, 3)).view(bsz, -1, 3, 3)
    eye = torch.eye(3, dtype=betas.dtype, device=betas.device)
    pose_feature = (rot[:, 1:] - eye).reshape(bsz, -1)
    v_posed = v_shaped + (pose_feature @ t.posedirs).view(bsz, nv, 3)
    posed_joints, rel_tf = batch_rigid_transform(rot, joints, t.parents, t.levels or None)
    tf = (t.weights @ rel_tf.reshape(bsz, -1, 12)).view(bsz, nv, 3, 4)
    verts = (tf[..., :3] @ v_posed.unsqueeze(-1)).squeeze(-1) + tf[..., 3]
    return verts, posed_joints


def _check(name: str, x, shape: tuple, ref: Tensor | None) -> Tensor:
    """Raise ValueError naming ``name`` if x is not a tensor of ``shape`` (None = any)."""
    if not torch.is_tensor(x):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = "(" + ", ".join("B" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    if ref is not None:
        if x.shape[0] != ref.shape[0]:
            raise ValueError(f"{name} has batch size {x.shape[0]}, betas has {ref.shape[0]}")
        if x.dtype != ref.dtype or x.device != ref.device:
            raise ValueError(f"{name} must have betas' dtype and device ({ref.dtype}, {ref.device}), "
                             f"got ({x.dtype}, {x.device})")
    return x


class HandLayer(torch.nn.Module):
    """The MANO-format hand as a torch module (no trainable parameters).

    Arguments of ``forward`` (B = batch size):

    - ``betas`` (B, 10): shape coefficients; sets the dtype and device;
    - ``full_pose`` (B, 48) rad axis-angle, global orientation first; or
      ``global_orient`` (B, 3) with ``pca`` (B, n), 1 <= n <= 45;
    - ``transl`` (B, 3) m, optional;
    - ``displacement`` (B, 778) m along the vertex normals, optional.
    """

    def __init__(self, model: HandModel):
        super().__init__()
        self.model = model
        self._cache: dict[tuple, HandTensors] = {}

    def tensors(self, device, dtype) -> HandTensors:
        """The model's arrays on ``device`` in ``dtype`` (cached)."""
        key = (torch.device(device), dtype)
        if key not in self._cache:
            self._cache[key] = HandTensors.from_model(self.model, device=device, dtype=dtype)
        return self._cache[key]

    @property
    def faces(self) -> Tensor:
        """(1538, 3) int64 faces on the CPU."""
        return torch.as_tensor(np.array(self.model.faces), dtype=torch.long)

    def forward(self, betas: Tensor, full_pose: Tensor | None = None, *, global_orient: Tensor | None = None,
                pca: Tensor | None = None, transl: Tensor | None = None,
                displacement: Tensor | None = None) -> HandOutput:
        nb = self.model.num_betas
        nv = self.model.num_vertices
        _check("betas", betas, (None, nb), None)
        if not betas.is_floating_point():
            raise ValueError(f"betas must be floating point, got {betas.dtype}")
        t = self.tensors(betas.device, betas.dtype)
        if full_pose is not None:
            if global_orient is not None or pca is not None:
                raise ValueError("give either full_pose or global_orient + pca, not both")
            _check("full_pose", full_pose, (None, 48), betas)
        else:
            if global_orient is None or pca is None:
                raise ValueError("give full_pose (B, 48) or both global_orient (B, 3) and pca (B, n)")
            _check("global_orient", global_orient, (None, 3), betas)
            _check("pca", pca, (None, None), betas)
            n = pca.shape[1]
            if not 1 <= n <= t.hands_components.shape[0]:
                raise ValueError(f"pca must have 1..{t.hands_components.shape[0]} columns, got {n}")
            full_pose = torch.cat([global_orient, pca @ t.hands_components[:n]], dim=1)
        if transl is not None:
            _check("transl", transl, (None, 3), betas)
        if displacement is not None:
            if displacement.dim() == 3 and displacement.shape[-1] == 1:
                displacement = displacement[..., 0]
            _check("displacement", displacement, (None, nv), betas)

        verts, joints = lbs(betas, full_pose, t)
        normals = vertex_normals(verts, t.faces)
        if displacement is not None:
            verts = verts + displacement.unsqueeze(-1) * normals
        if transl is not None:
            verts = verts + transl.unsqueeze(1)
            joints = joints + transl.unsqueeze(1)
        tips = verts[:, t.tip_vertex_ids]
        keypoints = torch.cat([joints, tips], dim=1)[:, t.keypoint_index]
        return HandOutput(vertices=verts, joints=joints, keypoints=keypoints, normals=normals, full_pose=full_pose)
