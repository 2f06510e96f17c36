"""Shape refinement (paper, "Annotation refinement", second stage); the stage
is `egopressure.stages.shape`.

Pose, translation and betas stay as the pose stage left them. Per frame the
variables are a displacement D (778,) metres along the normals N of the
pose-stage mesh M, so that M* = M + N D, and the pressure UV map T_P
(224 x 224, units of `pressure_scale_kpa`); a batch of frames shares one
appearance texture. The objective (paper eq. loss_shape_opt, supplementary
eq. geo_loss) is, per frame,

    L_shape = L_R(M*)                                   render objective, 7 views
            + w_insec (L_insec + L_pad)                  self-intersection, pad collision box
            + w_arap L_arap + w_n L_n + w_lap L_lap + w_off L_offset      L_G
            + w_P MSE(R_P, P_gt) + w_c |1[P_gt > thr] (R_D - Z_v2p)|_1     the virtual render

(the contact term over the contact cells the hand covers within
`contact_reach_m` of the pad: farther is a pose error, not a shape one)

R_P, R_D come from `VirtualPressureRenderer` (orthographic camera under the
pad, one image cell per sensel). Per batch:

1. T_P starts from the measured grid baked onto the lowest surface of M
   (`bake_pad_pressure`), D from 0;
2. Adam over `render.crop_schedule` on D, T_P and the texture jointly;
   displacements clamped to +-`max_displacement_m`, T_P to >= 0;
3. `pressure_iterations` more Adam steps on T_P alone (mesh fixed: one
   rasterization of the pad image, then shading only).

Outputs (docs/store-layout.md `shape`): the annotated mesh, its keypoints
(the pose stage's: the 21 keypoints of the LBS mesh, as MANO's joints and
the simulator's ground truth are; the displacement models soft tissue, so a
fingertip pressed flat keeps its skeleton's tip),
visible_vertices (a vertex is visible in a static view where it projects
onto a covered pixel of the hard render within `visibility_tol_m` of its
depth), and the pressure map as the release stores it: counts normalised by
the frame's maximum, `pressure_map_range` = [min, max] counts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from egopressure.fit.config import ShapeConfig
from egopressure.fit.inputs import PoseResult
from egopressure.fit.intersection import detect_collisions, mesh_intersection_loss, pad_collision_loss
from egopressure.fit.losses import (MeshTopology, arap_loss, contact_depth_loss, laplacian_loss, normal_consistency_loss,
                                    offset_loss, pressure_mse_loss)
from egopressure.fit.observations import FrameViews, ObservationSource
from egopressure.fit.pose_optimization import Fitter
from egopressure.fit.pressure_render import VirtualPressureRenderer
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.pad import kpa_to_counts

LOSS_NAMES = ("loss_total", "L_R", "L_M", "L_A", "L_D", "L_insec", "L_pad", "L_arap", "L_n", "L_lap", "L_offset",
              "L_P", "L_contact")
"""Per-frame losses the shape stage records: render terms (dimensionless), L_insec / L_pad (mm^2),
L_arap / L_lap (mm), L_n (dimensionless), L_offset (mm^2), L_P (MSE in pressure_scale_kpa^2), L_contact (mm)."""



@dataclass
class ShapeBatchResult:
    """One refined batch of B frames (numpy, float64 unless said otherwise).

    frames (B,); displacement (B, 778) metres; vertices (B, 778, 3) metres;
    pressure_uv_kpa (B, S, S) >= 0; rendered_kpa (B, 105, 185) the final
    virtual render of T_P; visible (B, 7, 778) bool; losses: LOSS_NAMES ->
    (B,); history: per Adam iteration of the joint phase, the batch's mean
    loss_total (for tests and the progress log); steps: iterations run."""

    frames: np.ndarray
    displacement: np.ndarray
    vertices: np.ndarray
    pressure_uv_kpa: np.ndarray
    rendered_kpa: np.ndarray
    visible: np.ndarray
    losses: dict[str, np.ndarray]
    history: list[float]
    steps: int


class ShapeRefiner:
    """What shape refinement needs for one hand: the `Fitter` (hand, render
    objective, collision part filter), the mesh topology of L_G and the
    virtual pressure renderer."""

    def __init__(self, fitter: Fitter, cfg: ShapeConfig):
        self.fitter, self.cfg = fitter, cfg
        dev = fitter.device
        nv = fitter.model.num_vertices
        self.topo = MeshTopology.from_faces(fitter.faces_np, nv, dev)
        obj = fitter.objective
        self.vrender = VirtualPressureRenderer(fitter.faces, obj.uv, obj.uv_faces, cfg.pad_supersample)

    # -- the objective -----------------------------------------------------------------

    def geometry_losses(self, verts: Tensor, ref: Tensor, disp: Tensor, collisions: Tensor) -> dict[str, Tensor]:
        """L_G terms per frame, (B,) each (see the module docstring)."""
        cfg, icfg, f = self.cfg, self.cfg.intersection, self.fitter
        zero = verts.new_zeros(verts.shape[0])
        return {
            "L_insec": (mesh_intersection_loss(verts, f.faces, collisions, icfg.sigma_mm, icfg.cone_height_factor)
                        if cfg.weight_intersection > 0 else zero),
            "L_pad": pad_collision_loss(verts, f.assets.pad_box, icfg.pad_tolerance_mm) if cfg.weight_intersection > 0 else zero,
            "L_arap": arap_loss(verts, ref, self.topo.edges),
            "L_n": normal_consistency_loss(verts, self.topo.faces, self.topo.face_pairs),
            "L_lap": laplacian_loss(verts, self.topo, ref),
            "L_offset": offset_loss(disp),
        }

    def total(self, L: dict[str, Tensor]) -> Tensor:
        """The weighted per-frame sum (B,) of the terms (L_R already weighted inside)."""
        c = self.cfg
        return (L["L_R"] + c.weight_intersection * (L["L_insec"] + L["L_pad"]) + c.weight_arap * L["L_arap"]
                + c.weight_normal * L["L_n"] + c.weight_laplacian * L["L_lap"] + c.weight_offset * L["L_offset"]
                + c.weight_pressure * L["L_P"] + c.weight_contact * L["L_contact"])

    def _detect(self, verts: Tensor) -> Tensor:
        if self.cfg.weight_intersection <= 0:
            return torch.zeros((0, 3), dtype=torch.long, device=verts.device)
        f = self.fitter
        t = time.perf_counter()
        out = detect_collisions(verts.detach(), f.faces_np,
                                f.part_filter if self.cfg.intersection.ignore_adjacent_parts else None)
        f.timer.add("collisions", time.perf_counter() - t)
        return out

    def evaluate(self, verts: Tensor, ref: Tensor, disp: Tensor, views: FrameViews, texture: Tensor | None,
                 tex_p: Tensor, measured: Tensor, contact: Tensor, collisions: Tensor) -> dict[str, Tensor]:
        """Every term of L_shape per frame (B,), plus "loss_total"."""
        f = self.fitter
        rend = f.render(verts, views, texture)
        R = f.objective.losses(rend, views)
        nv = views.valid.sum(-1).clamp_min(1).to(verts.dtype)
        L = {"L_R": f.objective.render_loss(R, views), "L_M": R["L_M"].sum(-1) / nv, "L_D": R["L_D"].sum(-1) / nv,
             "L_A": R["L_A"].sum(-1) / nv if "L_A" in R else verts.new_zeros(verts.shape[0])}
        L.update(self.geometry_losses(verts, ref, disp, collisions))
        t = time.perf_counter()
        pr = self.vrender.render(verts, tex_p)
        f.timer.add("pressure_render", time.perf_counter() - t)
        L["L_P"] = pressure_mse_loss(pr.pressure, measured)
        reach = pr.covered & (pr.height.detach().abs() < self.cfg.contact_reach_m)
        L["L_contact"] = contact_depth_loss(pr.height, reach, contact)
        L["loss_total"] = self.total(L)
        return L

    # -- one batch -------------------------------------------------------------------------

    def refine_batch(self, source: ObservationSource, frames: np.ndarray, ref_vertices: np.ndarray,
                     normals: np.ndarray, measured_kpa: np.ndarray, *, progress: Progress = NULL_PROGRESS,
                     step: int = 0, prefix: str = "shape") -> ShapeBatchResult:
        """Refine B frames: ref_vertices (B, 778, 3) and normals (B, 778, 3) of
        the pose stage, world metres; measured_kpa (B, 105, 185)."""
        cfg, f = self.cfg, self.fitter
        rcfg = cfg.render
        t0 = time.perf_counter()
        levels = list(rcfg.crop_schedule)
        all_views = {size: source.batch(frames, size) for size, _ in levels}
        f.timer.add("observations", time.perf_counter() - t0)
        finest = all_views[levels[-1][0]]
        ref = f.tensor(ref_vertices)
        nrm = f.tensor(normals)
        scale = cfg.pressure_scale_kpa
        measured = f.tensor(np.nan_to_num(measured_kpa)) / scale
        contact = measured * scale > cfg.contact_threshold_kpa
        S = cfg.pressure_uv_size
        tex_p = (self.vrender.bake_pad_pressure(measured, ref, S, cfg.bake_tolerance_m)[:, None]
                 if cfg.pressure_bake_init else measured.new_zeros((len(frames), 1, S, S)))
        tex_p = tex_p.clone().requires_grad_(cfg.weight_pressure > 0)
        texture = f.objective.init_texture(finest).requires_grad_(rcfg.weight_appearance > 0)
        disp = torch.zeros(ref.shape[:2], dtype=ref.dtype, device=ref.device, requires_grad=True)
        groups = [{"params": [disp], "lr": cfg.lr_displacement}]
        if tex_p.requires_grad:
            groups.append({"params": [tex_p], "lr": cfg.lr_pressure})
        if texture.requires_grad:
            groups.append({"params": [texture], "lr": cfg.lr_texture})
        opt = torch.optim.Adam(groups)
        tex = lambda: texture if texture.requires_grad else None  # noqa: E731
        collisions = torch.zeros((0, 3), dtype=torch.long, device=ref.device)
        history: list[float] = []
        it = 0
        for size, iters in levels:
            views = all_views[size]
            for _ in range(iters):
                opt.zero_grad(set_to_none=True)
                verts = ref + disp[..., None] * nrm
                if it % cfg.intersection_every == 0:
                    collisions = self._detect(verts)
                L = self.evaluate(verts, ref, disp, views, tex(), tex_p, measured, contact, collisions)
                total = L["loss_total"].mean()
                total.backward()
                opt.step()
                with torch.no_grad():
                    disp.clamp_(-cfg.max_displacement_m, cfg.max_displacement_m)
                    tex_p.clamp_(min=0.0)
                    texture.clamp_(0.0, 1.0)
                history.append(float(total.detach()))
                s = step + it
                progress.metric(f"{prefix}/loss_total", history[-1], s)
                for k in ("L_M", "L_D", "L_P", "L_contact", "L_offset"):
                    progress.metric(f"{prefix}/{k}", float(L[k].detach().mean()), s)
                it += 1
        verts = (ref + disp[..., None] * nrm).detach()
        # T_P alone: the pad image's fragments do not change any more.
        if tex_p.requires_grad and cfg.pressure_iterations > 0:
            frags = self.vrender.fragments(verts)
            popt = torch.optim.Adam([tex_p], lr=cfg.lr_pressure)
            for _ in range(cfg.pressure_iterations):
                popt.zero_grad(set_to_none=True)
                pr = self.vrender.shade(frags, tex_p)
                pressure_mse_loss(pr.pressure, measured).mean().backward()
                popt.step()
                with torch.no_grad():
                    tex_p.clamp_(min=0.0)
        with torch.no_grad():
            collisions = self._detect(verts)
            L = self.evaluate(verts, ref, disp, finest, tex(), tex_p, measured, contact, collisions)
            rendered = self.vrender.render(verts, tex_p).pressure * scale
            visible = visible_vertices_depth_test(f, verts, finest, cfg.visibility_tol_m)
        np_ = lambda x: x.detach().cpu().double().numpy()  # noqa: E731
        return ShapeBatchResult(np.asarray(frames), np_(disp), np_(verts), np_(tex_p[:, 0] * scale), np_(rendered),
                                visible.cpu().numpy(), {k: np_(v) for k, v in L.items()}, history, it)


@torch.no_grad()
def visible_vertices_depth_test(fitter: Fitter, verts: Tensor, views: FrameViews, tol_m: float = 0.004) -> Tensor:
    """(B, N, 778) bool: the vertex projects onto a pixel of view n's crop that
    the hard render covers, and its camera depth is within `tol_m` metres of
    that pixel's z-buffer (depth culling by the scene obstacles applies).
    False at unusable views. verts (B, 778, 3) world metres."""
    ev = fitter.objective.evaluate_hard(verts, views)
    S = views.size
    xy, z = views.cameras().project(verts)  # raster coordinates (B, N, V, 2), depth (B, N, V)
    col, row = xy[..., 0].floor().long(), xy[..., 1].floor().long()
    inside = (col >= 0) & (col < S) & (row >= 0) & (row < S)
    idx = (row.clamp(0, S - 1) * S + col.clamp(0, S - 1))
    zb = torch.gather(ev["depth"].flatten(-2), -1, idx)
    cov = torch.gather(ev["mask"].flatten(-2), -1, idx) > 0
    return inside & cov & (z <= zb + tol_m) & views.valid[..., None]


# -- a sequence -----------------------------------------------------------------------------


@dataclass
class ShapeFit:
    """Per-frame results of `refine_sequence` over T frames (NaN / 0 where not annotated)."""

    displacement: np.ndarray
    vertices: np.ndarray
    pressure_uv_kpa: np.ndarray
    rendered_kpa: np.ndarray
    visible: np.ndarray
    losses: np.ndarray
    has_annotation: np.ndarray
    history: list[list[float]]
    steps: int


def refine_sequence(refiner: ShapeRefiner, source: ObservationSource, pose: PoseResult, measured_kpa: np.ndarray,
                    progress: Progress = NULL_PROGRESS, prefix: str = "shape",
                    frames: np.ndarray | None = None) -> ShapeFit:
    """Shape refinement of every frame the pose stage annotated (or of
    `frames`, a subset of them), in batches of `cfg.batch_size`.
    measured_kpa (T, 105, 185)."""
    cfg = refiner.cfg
    T = len(pose.has_annotation)
    S = cfg.pressure_uv_size
    todo = np.flatnonzero(pose.has_annotation)
    if frames is not None:
        todo = np.asarray([t for t in frames if pose.has_annotation[t]], dtype=np.int64)
    res = ShapeFit(np.full((T, 778), np.nan), np.full((T, 778, 3), np.nan), np.zeros((T, S, S), np.float32),
                   np.full((T,) + measured_kpa.shape[1:], np.nan, np.float32), np.zeros((T, 7, 778), bool),
                   np.full((T, len(LOSS_NAMES)), np.nan), np.zeros(T, bool), [], 0)
    step = 0
    for i in range(0, len(todo), cfg.batch_size):
        fr = todo[i:i + cfg.batch_size]
        r = refiner.refine_batch(source, fr, pose.vertices[fr], pose.normals[fr], measured_kpa[fr],
                                 progress=progress, step=step, prefix=prefix)
        step += r.steps
        res.displacement[fr], res.vertices[fr] = r.displacement, r.vertices
        res.pressure_uv_kpa[fr], res.rendered_kpa[fr], res.visible[fr] = r.pressure_uv_kpa, r.rendered_kpa, r.visible
        res.losses[fr] = np.stack([r.losses[k] for k in LOSS_NAMES], -1)
        res.has_annotation[fr] = True
        res.history.append(r.history)
        progress.advance(f"{prefix} frames", int(res.has_annotation.sum()), int(len(todo)))
    res.steps = step
    return res


def uv_pressure_to_release(uv_kpa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """UV pressure (T, S, S) kPa -> the release's pressure_map (T, S, S)
    float32 (counts / the frame's max; 0 where there is none) and
    pressure_map_range (T, 2) [min, max] counts, so that map x range[1] = counts."""
    counts = kpa_to_counts(np.maximum(np.nan_to_num(uv_kpa), 0.0)).astype(np.float32)
    flat = counts.reshape(len(counts), -1)
    hi, lo = flat.max(1), flat.min(1)
    scale = np.where(hi > 0, hi, 1.0).astype(np.float32)
    return (counts / scale[:, None, None]).astype(np.float32), np.stack([lo, hi], 1).astype(np.float32)


def release_to_uv_pressure_kpa(pressure_map: np.ndarray, pressure_map_range: np.ndarray) -> np.ndarray:
    """Inverse of `uv_pressure_to_release`: (T, S, S) kPa."""
    from egopressure.rig.pad import counts_to_kpa

    return counts_to_kpa(np.asarray(pressure_map, np.float32) * np.asarray(pressure_map_range)[:, 1, None, None])


__all__ = ["LOSS_NAMES", "ShapeBatchResult", "ShapeFit", "ShapeRefiner", "refine_sequence", "release_to_uv_pressure_kpa",
           "uv_pressure_to_release", "visible_vertices_depth_test"]
