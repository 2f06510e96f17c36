"""The representation floor: how close the fitter's 778-vertex model can get to
the simulator's fine hand (`egopressure.synth.fine_hand`) at all.

`representation_floor(poses)` poses the fine hand with the driving parameters
(named articulations of `egopressure.hand.poses`, zero orientation and
translation, the given betas), then fits the fitter's model (full 45-D
articulation and global orientation and translation per frame, betas shared
by the frames) to those surfaces, started from the true driving parameters,
with Adam on the two-way squared surface distance:

- every fitted vertex to its nearest point of the fine surface (a dense,
  fixed set of points on every fine triangle, `egopressure.qa.metrics.triangle_grid`), and
- every fine vertex to its nearest point of the fitted surface (the same
  kind of samples of the 778-vertex mesh, differentiable in the parameters),

nearest points recomputed every few steps (`match_every`). The figures of the
result are exact point-to-triangle distances
(`egopressure.qa.metrics.surface_distance_mm`), millimetres. They measure the
skeleton, skinning and surface differences between the two hands, not the
pipeline: a pipeline's fit cannot be expected to come closer. The fit is
local, from the truth, so its figure is an upper bound of the true floor
that creeps down slowly with more steps (`DEFAULT_STEPS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from egopressure.hand import poses as hand_poses
from egopressure.hand.lbs import HandLayer
from egopressure.hand.model import mirror_axis_angle
from egopressure.qa.clicks import TIP_KEYPOINTS
from egopressure.qa.metrics import surface_distance_mm, triangle_grid
from egopressure.synth.fine_hand import FineHandRig, fine_hand

DEFAULT_POSES = ("flat", "index_point", "cupped", "fist")
"""Named articulations of the default floor (flat to flexed)."""
DEFAULT_STEPS = 1000
"""Adam steps of the default fit. The figure still creeps down with more: measured on the default poses,
1.19 mm at 1000 steps, 1.16 at 3000 (see `benchmarks/hand_floor.py`)."""
BETAS_LR_FACTOR = 10.0
"""The betas' learning rate relative to the pose's (2e-3 per step moves a beta by one unit in no fewer
than 500 steps). Measured on the default poses at 300 steps: 1.29 mm at 1x, 1.22 mm at 10x."""


@dataclass(frozen=True)
class FloorResult:
    """The representation floor (millimetres).

    - `mean_mm`: mean surface distance, the mean of the two directions below;
    - `fitted_to_true_mm`: mean distance of the fitted 778 vertices to the fine surface;
    - `true_to_fitted_mm`: mean distance of the fine vertices to the fitted surface;
    - `start_mean_mm`: the same two-way mean at the driving parameters (before the fit);
    - `per_frame_mm` (T,): two-way mean per frame; `poses`: their names;
    - `mpjpe_mm`, `tips_mm`: the fitted model's 21 keypoints (its joints and tip vertices) against the
      fine hand's (its rotation centres, tips its nail-tip points), mean over the keypoints and frames, and
      the 5 tips alone: what the QA's MPJPE / tips error of a fine session cannot go below either, since
      the two hands define their keypoints differently; `start_mpjpe_mm`, `start_tips_mm`: the same at
      the driving parameters;
    - `loss_curve`: the fit's loss (mean squared distance, mm^2) per step.
    """

    mean_mm: float
    fitted_to_true_mm: float
    true_to_fitted_mm: float
    start_mean_mm: float
    per_frame_mm: np.ndarray
    poses: tuple[str, ...]
    mpjpe_mm: float
    tips_mm: float
    start_mpjpe_mm: float
    start_tips_mm: float
    loss_curve: list[float] = field(default_factory=list)


def _two_way(fit_v: np.ndarray, faces778: np.ndarray, true_v: np.ndarray, faces_f: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([surface_distance_mm(x, y, faces_f).mean() for x, y in zip(fit_v, true_v)])
    b = np.array([surface_distance_mm(y, x, faces778).mean() for x, y in zip(fit_v, true_v)])
    return a, b


def representation_floor(poses: tuple[str, ...] = DEFAULT_POSES, side: str = "right",
                         betas: np.ndarray | None = None, steps: int = DEFAULT_STEPS, lr: float = 2e-3,
                         samples_per_side: int = 2, match_every: int = 4,
                         betas_lr_factor: float = BETAS_LR_FACTOR) -> FloorResult:
    """Fit the fitter's model to the fine hand in `poses` (see the module
    docstring). `betas` (10,) of both hands (None: zeros); `steps` Adam steps
    at learning rate `lr` (radians and metres), `lr * betas_lr_factor` for
    the betas; nearest points are matched again every `match_every` steps."""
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
    bary_f = triangle_grid(samples_per_side)
    trees = []
    for v in true.vertices:
        pts = np.einsum("sk,fkc->fsc", bary_f, v[faces_f]).reshape(-1, 3)
        trees.append((cKDTree(pts), pts))
    layer = HandLayer(model)
    faces778 = np.array(model.faces, np.int64)  # a writable copy (torch)
    ft = torch.as_tensor(faces778)
    bary = torch.as_tensor(triangle_grid(samples_per_side))
    dt = torch.float64
    p_orient = torch.zeros((T, 3), dtype=dt, requires_grad=True)
    p_art = torch.as_tensor(art.copy(), dtype=dt).requires_grad_(True)
    p_transl = torch.zeros((T, 3), dtype=dt, requires_grad=True)
    p_betas = torch.as_tensor(betas.copy(), dtype=dt).requires_grad_(True)
    opt = torch.optim.Adam([{"params": [p_orient, p_art, p_transl]},
                            {"params": [p_betas], "lr": lr * betas_lr_factor}], lr=lr)
    true_t = torch.as_tensor(true.vertices)
    curve = []

    def model_output():
        return layer(p_betas.expand(T, -1), full_pose=torch.cat([p_orient, p_art], 1), transl=p_transl)

    def forward():
        return model_output().vertices

    with torch.no_grad():
        start = model_output()
        start_v, start_k = start.vertices.numpy().copy(), start.keypoints.numpy().copy()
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
        fit = model_output()
        fit_v, fit_k = fit.vertices.numpy(), fit.keypoints.numpy()
    a, b = _two_way(fit_v, faces778, true.vertices, faces_f)
    a0, b0 = _two_way(start_v, faces778, true.vertices, faces_f)
    per = 0.5 * (a + b)

    def keypoint_mm(k: np.ndarray, which) -> float:
        return float(1000 * np.linalg.norm(k[:, which] - true.keypoints[:, which], axis=-1).mean())

    every, tips = slice(None), list(TIP_KEYPOINTS)
    return FloorResult(mean_mm=float(per.mean()), fitted_to_true_mm=float(a.mean()), true_to_fitted_mm=float(b.mean()),
                       start_mean_mm=float((0.5 * (a0 + b0)).mean()), per_frame_mm=per, poses=tuple(poses),
                       mpjpe_mm=keypoint_mm(fit_k, every), tips_mm=keypoint_mm(fit_k, tips),
                       start_mpjpe_mm=keypoint_mm(start_k, every), start_tips_mm=keypoint_mm(start_k, tips),
                       loss_curve=curve)


__all__ = ["BETAS_LR_FACTOR", "DEFAULT_POSES", "DEFAULT_STEPS", "FloorResult", "representation_floor", "surface_distance_mm"]
