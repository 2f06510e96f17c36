"""Pose optimization (paper, "Annotation refinement", first stage) and the pose stage.

Variables per frame: global orientation (3, axis-angle), 25 PCA pose
coefficients and translation (3, metres); betas fixed (from β-calibration).
Frames are optimized in temporal batches of B consecutive annotated frames
over all static views with

    L_pose = L_R + w_insec L_insec + w_pad L_pad + w_temp L_temp

(L_R the render objective of `egopressure.fit.objective`, L_insec the
self-intersection loss, L_pad the pad's collision box, L_temp the temporal
continuity of the 21 joints over frames consecutive on the timeline; the
previous batch's last two frames join the temporal term as fixed context so
that batches meet smoothly).

Per batch:

1. start: per frame the best (lowest `_frame_objective`: L_R + intersection
   + pad terms) of init's estimate with the translation corrected by the
   previous batch's median correction, the previous batch's last
   orientation and articulation on that translation (warm start), and init
   as it is (a batch that failed must not pass its correction on);
2. translation alignment (`align_translation`): Gauss-Newton steps moving
   each frame so that the hard-rendered silhouettes' centroids and median
   depths match the observed ones in every view (cheap, no gradients through
   the rasterizer; it removes most of the root error before the render
   iterations);
3. Adam over the coarse-to-fine crop levels (`render.crop_schedule`), the
   learning rates decayed at each level; colliding triangle pairs are
   re-detected every `intersection_every` iterations;
4. a frame whose objective ends above its start's keeps the start
   (`revert_diverged`, flag 8): the demo's palm press had a frame thrown
   79 mm off, whose batch's correction then misplaced the next batches.
The first batch has no predecessor to warm-start from. With
`backward_pass`, its frames whose objective ends above `backward_pass_ratio`
times the second batch's median are optimized once more after the forward
pass, from the second batch's first frame (orientation and articulation,
translation corrected by that batch's median correction) as a further start,
betas fixed (in β-calibration too), and each keeps the lower objective of its
two results: on the demo's palm press the hand comes down onto the pad in the
first batch, whose frames stayed 3-11 mm off while every later batch reached
2 mm.

`optimize_sequence` runs the batches over a sequence (also used by
β-calibration with a shared, l2-regularized betas variable);
the stage is `egopressure.stages.pose`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from egopressure.assets import AssetsConfig
from egopressure.fit.config import PoseConfig
from egopressure.fit.inputs import InitEstimate
from egopressure.fit.intersection import PartFilter, detect_collisions, mesh_intersection_loss, pad_collision_loss
from egopressure.fit.losses import temporal_continuity_loss
from egopressure.fit.objective import RenderObjective
from egopressure.fit.observations import FrameViews, ObservationSource
from egopressure.hand.lbs import HandLayer, HandOutput
from egopressure.hand.loader import load_hand_model
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.timing import Timer

LOSS_NAMES = ("loss_total", "L_R", "L_M", "L_A", "L_D", "L_insec", "L_pad", "L_temp")
"""Per-frame losses the pose stage records (L_temp: the batch's value)."""

FLAG_FEW_VIEWS = 1
"""Frame not annotated: fewer usable views than `render.min_views`."""
FLAG_BETAS_FALLBACK = 2
"""Betas came from init, not from a β-calibration."""
FLAG_NO_INIT = 4
"""Frame not annotated: init has no finite estimate."""
FLAG_REVERTED = 8
"""Annotated with its start: the iterations left the frame's objective (`_frame_objective`) above the start's."""


def resolve_device(device=None) -> torch.device:
    """`device` or, when None / "auto", CUDA if available, else CPU."""
    if device is None or str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


class Fitter:
    """What the fitting stages share for one hand: the hand layer, the render
    objective, the part filter of the intersection loss, the device."""

    def __init__(self, assets: AssetsConfig, side: str, render_cfg, device=None, dtype=torch.float32):
        self.device = resolve_device(device)
        self.dtype = dtype
        self.assets = assets
        self.model = load_hand_model(assets.hand_model, side)
        self.layer = HandLayer(self.model)
        self.objective = RenderObjective(render_cfg, self.model, self.device, dtype)
        self.faces_np = np.asarray(self.model.faces)
        self.faces = self.objective.faces
        self.part_filter = PartFilter(self.model)
        self.components = np.asarray(self.model.hands_components)
        self.timer = Timer()

    def forward(self, betas: Tensor, orient: Tensor, pca: Tensor, transl: Tensor,
                displacement: Tensor | None = None) -> HandOutput:
        """The hand of B frames: betas (10,) or (B, 10), orient (B, 3), pca (B, n), transl (B, 3)."""
        b = orient.shape[0]
        betas = betas.expand(b, -1) if betas.ndim == 1 else betas
        return self.layer(betas, global_orient=orient, pca=pca, transl=transl, displacement=displacement)

    def render(self, verts: Tensor, views: FrameViews, texture: Tensor | None = None) -> dict[str, Tensor]:
        t = time.perf_counter()
        out = self.objective.render(verts, views, texture)
        self.timer.add("render", time.perf_counter() - t)
        return out

    def tensor(self, a, dtype=None) -> Tensor:
        return torch.as_tensor(np.asarray(a), dtype=dtype or self.dtype, device=self.device)


# -- translation alignment -------------------------------------------------------


@torch.no_grad()
def align_translation(fitter: Fitter, betas: Tensor, orient: Tensor, pca: Tensor, transl: Tensor, views: FrameViews,
                      steps: int = 2, max_step_m: float = 0.03) -> Tensor:
    """Translation (B, 3) moved so that, in every usable view, the hard
    silhouette's centroid lands on the observed mask's centroid and the
    median rendered depth on the median measured depth (see the module
    docstring). Gauss-Newton on the linearised projection of the vertex mean."""
    transl = transl.clone()
    S = views.size
    ys, xs = torch.meshgrid(torch.arange(S, device=transl.device, dtype=transl.dtype),
                            torch.arange(S, device=transl.device, dtype=transl.dtype), indexing="ij")
    for _ in range(steps):
        out = fitter.forward(betas, orient, pca, transl)
        t0 = time.perf_counter()
        ev = fitter.objective.evaluate_hard(out.vertices, views)
        fitter.timer.add("render", time.perf_counter() - t0)
        sil, depth = ev["mask"], ev["depth"]
        tgt = views.mask
        a_r, a_t = sil.sum((-2, -1)), tgt.sum((-2, -1))
        ok = views.valid & (a_r > 3) & (a_t > 3)
        cr = torch.stack([(sil * xs).sum((-2, -1)), (sil * ys).sum((-2, -1))], -1) / a_r.clamp_min(1)[..., None]
        ct = torch.stack([(tgt * xs).sum((-2, -1)), (tgt * ys).sum((-2, -1))], -1) / a_t.clamp_min(1)[..., None]
        X = out.vertices.mean(1)  # (B, 3)
        pc = torch.einsum("bnij,bj->bni", views.R, X) + views.T  # (B, N, 3) camera frame
        z = pc[..., 2].clamp_min(1e-3)
        fx, fy = views.K[..., 0, 0], views.K[..., 1, 1]
        # d(u, v)/dX = [fx/z (r0 - x/z r2); fy/z (r1 - y/z r2)]
        r0, r1, r2 = views.R[..., 0, :], views.R[..., 1, :], views.R[..., 2, :]
        ju = (fx / z)[..., None] * (r0 - (pc[..., 0] / z)[..., None] * r2)
        jv = (fy / z)[..., None] * (r1 - (pc[..., 1] / z)[..., None] * r2)
        e = ct - cr  # (B, N, 2) pixels
        # Depth rows: median depth difference, expressed in pixels (x fx / z).
        d_obs = _masked_median(views.depth, (views.depth > 0) & (tgt > 0.5))
        d_ren = _masked_median(depth, depth > 0)
        ok_d = ok & torch.isfinite(d_obs) & torch.isfinite(d_ren)
        jd = (fx / z)[..., None] * r2
        ed = torch.where(ok_d, (d_obs - d_ren) * fx / z, torch.zeros_like(z))
        w = ok.to(X.dtype)[..., None]
        wd = ok_d.to(X.dtype)[..., None]
        A = (torch.einsum("bni,bnj->bij", ju * w, ju) + torch.einsum("bni,bnj->bij", jv * w, jv)
             + torch.einsum("bni,bnj->bij", jd * wd, jd))
        rhs = (ju * w * e[..., :1]).sum(1) + (jv * w * e[..., 1:]).sum(1) + (jd * wd * ed[..., None]).sum(1)
        A = A + 1e-3 * torch.eye(3, dtype=A.dtype, device=A.device) * A.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None]
        good = ok.sum(1) >= 2
        delta = torch.linalg.solve(A, rhs[..., None])[..., 0]
        n = delta.norm(dim=-1, keepdim=True)
        delta = delta * (max_step_m / n.clamp_min(max_step_m))
        transl = transl + torch.where(good[:, None] & torch.isfinite(delta), delta, torch.zeros_like(delta))
    return transl


def _masked_median(x: Tensor, m: Tensor) -> Tensor:
    """Median of x (..., H, W) over m, (...) (NaN where m is empty)."""
    flat = torch.where(m, x, torch.full_like(x, float("nan"))).flatten(-2)
    return torch.nanmedian(flat, dim=-1).values


# -- one batch ------------------------------------------------------------------------


@dataclass
class BatchResult:
    """One optimized batch (B frames): parameters (numpy), the hand, losses."""

    frames: np.ndarray
    orient: np.ndarray
    pca: np.ndarray
    transl: np.ndarray
    vertices: np.ndarray
    keypoints: np.ndarray
    normals: np.ndarray
    losses: dict[str, np.ndarray]
    joints_tensor: Tensor
    steps: int
    reverted: np.ndarray | None = None
    """(B,) bool: frames the iterations left worse than their start, put back to it."""


def _frame_objective(fitter: Fitter, betas: Tensor, orient, pca, transl, views: FrameViews, cfg: PoseConfig) -> Tensor:
    """(B,) a frame's objective without the texture and the temporal term: L_R
    (mask and depth) + w_insec L_insec + w_pad L_pad. It ranks the starts of a
    batch and tells whether the iterations improved a frame."""
    icfg = cfg.intersection
    with torch.no_grad():
        out = fitter.forward(betas, orient, pca, transl)
        rend = fitter.render(out.vertices, views, None)
        loss = fitter.objective.render_loss(fitter.objective.losses(rend, views), views)
        if cfg.weight_intersection > 0:
            col = detect_collisions(out.vertices, fitter.faces_np,
                                    fitter.part_filter if icfg.ignore_adjacent_parts else None)
            loss = loss + cfg.weight_intersection * mesh_intersection_loss(out.vertices, fitter.faces, col,
                                                                           icfg.sigma_mm, icfg.cone_height_factor)
        if cfg.weight_pad_collision > 0:
            loss = loss + cfg.weight_pad_collision * pad_collision_loss(out.vertices, fitter.assets.pad_box,
                                                                        icfg.pad_tolerance_mm)
        return loss


def pose_optimization(fitter: Fitter, source: ObservationSource, frames: np.ndarray, betas: Tensor,
                      start: dict[str, np.ndarray], cfg: PoseConfig, *, candidates: list[dict[str, np.ndarray]] = (),
                      context: Tensor | None = None, context_frames: np.ndarray | None = None,
                      iterations_factor: float = 1.0, betas_param: Tensor | None = None, betas_lr: float = 0.0,
                      betas_weight: float = 0.0, max_abs_beta: float = 3.0, betas_step_scale: Tensor | None = None,
                      progress: Progress = NULL_PROGRESS, step: int = 0, prefix: str = "pose",
                      revert_diverged: bool = True) -> BatchResult:
    """Optimize one temporal batch (see the module docstring).

    frames (B,) timeline indices; betas (10,); start: {"orient" (B, 3),
    "pca" (B, n), "transl" (B, 3)}; candidates: other starts, each frame
    takes the one with the lowest `_frame_objective`; context (C, 21, 3)
    fixed joints of the timeline frames `context_frames` (C,) before the batch. With
    `betas_param` (a (10,) tensor) the betas are optimized too (β-calibration)
    with `betas_lr`, an l2 weight and clamping to +-`max_abs_beta`, and
    written back into it. `betas_step_scale` (10,) scales each beta's Adam
    step (Adam's step does not depend on the gradient's size, so without it a
    beta that barely changes the mesh moves as fast as one that does).
    Reports `<prefix>/loss_total` etc. per iteration through `progress`
    (step = `step` + iteration). Starts are ranked by `_frame_objective`;
    with `revert_diverged`, a frame whose `_frame_objective` at the finest
    level ends above its start's keeps its start (`BatchResult.reverted`)."""
    rcfg = cfg.render
    levels = [(size, max(1, int(round(iters * iterations_factor))) if iters > 0 else 0)
              for size, iters in rcfg.crop_schedule]
    t0 = time.perf_counter()
    all_views = {size: source.batch(frames, size) for size, _ in levels}
    fitter.timer.add("observations", time.perf_counter() - t0)
    first = all_views[levels[0][0]]
    if betas_param is not None:
        # betas = base + scale * z with z the Adam variable: per-beta step sizes.
        betas_base = betas_param.detach().clone()
        betas_scale = (torch.ones_like(betas_base) if betas_step_scale is None
                       else betas_step_scale.to(betas_base).clamp_min(1e-6))
        betas_z = torch.zeros_like(betas_base, requires_grad=True)

        def current_betas() -> Tensor:
            return betas_base + betas_scale * betas_z
    else:
        def current_betas() -> Tensor:
            return betas
    use_betas = current_betas().detach()
    texture = fitter.objective.init_texture(all_views[levels[-1][0]]).requires_grad_(rcfg.weight_appearance > 0)

    def tens(d):
        return fitter.tensor(d["orient"]), fitter.tensor(d["pca"]), fitter.tensor(d["transl"])

    orient, pca, transl = tens(start)
    if cfg.align_translation:
        transl = align_translation(fitter, use_betas.detach(), orient, pca, transl, first)
    if candidates:
        best = _frame_objective(fitter, use_betas.detach(), orient, pca, transl, first, cfg)
        for cand in candidates:
            o2, p2, t2 = tens(cand)
            if cfg.align_translation:
                t2 = align_translation(fitter, use_betas.detach(), o2, p2, t2, first)
            loss2 = _frame_objective(fitter, use_betas.detach(), o2, p2, t2, first, cfg)
            better = (loss2 < best)[:, None]
            orient, pca, transl = torch.where(better, o2, orient), torch.where(better, p2, pca), torch.where(better, t2, transl)
            best = torch.minimum(best, loss2)

    # The start as the finest level sees it: a frame the iterations leave worse is put back.
    finest = all_views[levels[-1][0]]
    start_params = tuple(x.detach().clone() for x in (orient, pca, transl))
    start_loss = _frame_objective(fitter, use_betas.detach(), *start_params, finest, cfg) if revert_diverged else None
    orient, pca, transl = (x.clone().requires_grad_(True) for x in (orient, pca, transl))
    groups = [{"params": [orient], "lr": cfg.lr_orient}, {"params": [pca], "lr": cfg.lr_pose},
              {"params": [transl], "lr": cfg.lr_transl}]
    if texture.requires_grad:
        groups.append({"params": [texture], "lr": cfg.lr_texture})
    if betas_param is not None:
        groups.append({"params": [betas_z], "lr": betas_lr})
    base_lr = [g["lr"] for g in groups]
    opt = torch.optim.Adam(groups)
    collisions = torch.zeros((0, 3), dtype=torch.long, device=fitter.device)
    icfg = cfg.intersection
    it = 0
    last = {}
    for level, (size, iters) in enumerate(levels):
        views = all_views[size]
        for g, lr in zip(opt.param_groups, base_lr):
            g["lr"] = lr * cfg.lr_decay ** level
        for _ in range(iters):
            opt.zero_grad(set_to_none=True)
            use_betas = current_betas()
            out = fitter.forward(use_betas, orient, pca, transl)
            rend = fitter.render(out.vertices, views, texture if texture.requires_grad else None)
            L = fitter.objective.losses(rend, views)
            l_r = fitter.objective.render_loss(L, views)
            if cfg.weight_intersection > 0:
                if it % cfg.intersection_every == 0:
                    t1 = time.perf_counter()
                    collisions = detect_collisions(out.vertices, fitter.faces_np,
                                                   fitter.part_filter if icfg.ignore_adjacent_parts else None)
                    fitter.timer.add("collisions", time.perf_counter() - t1)
                l_insec = mesh_intersection_loss(out.vertices, fitter.faces, collisions, icfg.sigma_mm,
                                                 icfg.cone_height_factor)
            else:
                l_insec = l_r.new_zeros(l_r.shape)
            l_pad = (pad_collision_loss(out.vertices, fitter.assets.pad_box, icfg.pad_tolerance_mm) if cfg.weight_pad_collision > 0
                     else l_r.new_zeros(l_r.shape))
            l_temp = (temporal_continuity_loss(out.keypoints, context, frames, context_frames, cfg.temporal_max_gap_frames)
                      if cfg.weight_temporal > 0 else l_r.new_zeros(()))
            per_frame = l_r + cfg.weight_intersection * l_insec + cfg.weight_pad_collision * l_pad
            total = per_frame.mean() + cfg.weight_temporal * l_temp
            if cfg.weight_pose_prior > 0:
                total = total + cfg.weight_pose_prior * pca.square().sum(-1).mean()
            if betas_param is not None and betas_weight > 0:
                total = total + betas_weight * use_betas.square().sum()
            total.backward()
            opt.step()
            if betas_param is not None:
                with torch.no_grad():
                    clamped = (betas_base + betas_scale * betas_z).clamp(-max_abs_beta, max_abs_beta)
                    betas_z.copy_((clamped - betas_base) / betas_scale)
            with torch.no_grad():
                texture.clamp_(0.0, 1.0)
            s = step + it
            progress.metric(f"{prefix}/loss_total", float(total.detach()), s)
            for k in ("L_M", "L_A", "L_D"):
                if k in L:
                    progress.metric(f"{prefix}/{k}", float(_view_mean(L[k].detach(), views)), s)
            progress.metric(f"{prefix}/L_insec", float(l_insec.detach().mean()), s)
            progress.metric(f"{prefix}/L_temp", float(l_temp.detach()), s)
            it += 1
    # Final state: losses at the finest level.
    views = all_views[levels[-1][0]]
    with torch.no_grad():
        use_betas = current_betas()
        if betas_param is not None:
            betas_param.copy_(use_betas)
        if revert_diverged:
            end_loss = _frame_objective(fitter, use_betas, orient, pca, transl, views, cfg)
            worse = (end_loss > start_loss)[:, None]
            if bool(worse.any()):
                for x, x0 in zip((orient, pca, transl), start_params):
                    x.copy_(torch.where(worse, x0, x))
        reverted = worse[:, 0] if revert_diverged else torch.zeros(len(frames), dtype=torch.bool)
        out = fitter.forward(use_betas, orient, pca, transl)
        rend = fitter.render(out.vertices, views, texture if texture.requires_grad else None)
        L = fitter.objective.losses(rend, views)
        l_r = fitter.objective.render_loss(L, views)
        collisions = detect_collisions(out.vertices, fitter.faces_np,
                                       fitter.part_filter if icfg.ignore_adjacent_parts else None)
        l_insec = mesh_intersection_loss(out.vertices, fitter.faces, collisions, icfg.sigma_mm, icfg.cone_height_factor)
        l_pad = pad_collision_loss(out.vertices, fitter.assets.pad_box, icfg.pad_tolerance_mm)
        l_temp = temporal_continuity_loss(out.keypoints, context, frames, context_frames, cfg.temporal_max_gap_frames)
        nv = views.valid.sum(-1).clamp_min(1)
        last = {
            "L_R": l_r, "L_M": L["L_M"].sum(-1) / nv, "L_D": L["L_D"].sum(-1) / nv,
            "L_A": (L["L_A"].sum(-1) / nv) if "L_A" in L else torch.zeros_like(l_r),
            "L_insec": l_insec, "L_pad": l_pad, "L_temp": l_temp.expand_as(l_r),
        }
        last["loss_total"] = (l_r + cfg.weight_intersection * l_insec + cfg.weight_pad_collision * l_pad
                              + cfg.weight_temporal * l_temp)
    np_ = lambda x: x.detach().cpu().double().numpy()  # noqa: E731
    return BatchResult(frames, np_(orient), np_(pca), np_(transl), np_(out.vertices), np_(out.keypoints),
                       np_(out.normals), {k: np_(v) for k, v in last.items()}, out.keypoints.detach(), it,
                       reverted.cpu().numpy())


def _view_mean(x: Tensor, views: FrameViews) -> Tensor:
    return x.sum() / views.valid.sum().clamp_min(1)


# -- a sequence -----------------------------------------------------------------------


@dataclass
class SequenceFit:
    """Per-frame results of `optimize_sequence` (T frames; NaN where not annotated)."""

    orient: np.ndarray
    pca: np.ndarray
    transl: np.ndarray
    vertices: np.ndarray
    keypoints: np.ndarray
    normals: np.ndarray
    losses: np.ndarray
    has_annotation: np.ndarray
    flags: np.ndarray
    steps: int
    betas: np.ndarray


def annotatable_frames(source: ObservationSource, init: InitEstimate, min_views: int) -> tuple[np.ndarray, np.ndarray]:
    """(T,) bool frames to annotate and (T,) uint8 flags of the others."""
    use = source.usable_views()
    finite = np.isfinite(init.full_pose).all(1) & np.isfinite(init.transl).all(1)
    flags = np.zeros(len(use), np.uint8)
    flags[use.sum(1) < min_views] |= FLAG_FEW_VIEWS
    flags[~finite] |= FLAG_NO_INIT
    return flags == 0, flags


def _objective_of(losses: np.ndarray, cfg: PoseConfig) -> np.ndarray:
    """(F,) `_frame_objective` of recorded per-frame losses (F, len(LOSS_NAMES))."""
    i = {k: LOSS_NAMES.index(k) for k in ("L_R", "L_insec", "L_pad")}
    return (losses[:, i["L_R"]] + cfg.weight_intersection * losses[:, i["L_insec"]]
            + cfg.weight_pad_collision * losses[:, i["L_pad"]])


def _backward_pass(fitter: Fitter, source: ObservationSource, init: InitEstimate, init_pca: np.ndarray,
                   betas: Tensor, first: np.ndarray, second: BatchResult, res: "SequenceFit", cfg: PoseConfig,
                   **kw) -> int:
    """Re-optimize the first batch's frames (`first` (B,) timeline indices)
    whose objective in `res` ends above `cfg.backward_pass_ratio` times the
    second batch's median, with the second batch's first frame as a further
    start; a frame keeps the lower objective of its two results. Updates
    `res` in place; returns the iterations run."""
    obj = _objective_of(res.losses[first], cfg)
    bad = first[obj > cfg.backward_pass_ratio * np.median(_objective_of(np.stack(
        [second.losses[k] for k in LOSS_NAMES], -1), cfg))]
    if not len(bad):
        return 0
    correction = np.median(second.transl - init.transl[second.frames], axis=0)
    start = {"orient": init.full_pose[bad, :3], "pca": init_pca[bad], "transl": init.transl[bad] + correction}
    cand = {"orient": np.repeat(second.orient[:1], len(bad), 0), "pca": np.repeat(second.pca[:1], len(bad), 0),
            "transl": start["transl"]}
    # the forward pass's own result is a start too: the second pass can only keep or lower the objective
    keep = {"orient": res.orient[bad], "pca": res.pca[bad], "transl": res.transl[bad]}
    r = pose_optimization(fitter, source, bad, betas, start, cfg, candidates=[cand, keep],
                          revert_diverged=cfg.revert_diverged, **kw)
    new = np.stack([r.losses[k] for k in LOSS_NAMES], -1)
    better = _objective_of(new, cfg) < _objective_of(res.losses[bad], cfg)
    fr = bad[better]
    if len(fr):
        res.orient[fr], res.pca[fr], res.transl[fr] = r.orient[better], r.pca[better], r.transl[better]
        res.vertices[fr], res.keypoints[fr], res.normals[fr] = (r.vertices[better], r.keypoints[better],
                                                                r.normals[better])
        res.losses[fr] = new[better]
        res.flags[fr] &= ~np.uint8(FLAG_REVERTED)
        if r.reverted is not None:
            res.flags[fr[r.reverted[better]]] |= FLAG_REVERTED
    return r.steps


def optimize_sequence(fitter: Fitter, source: ObservationSource, init: InitEstimate, betas: np.ndarray,
                      cfg: PoseConfig, frames: np.ndarray | None = None, *, betas_param: Tensor | None = None,
                      betas_lr: float = 0.0, betas_weight: float = 0.0, max_abs_beta: float = 3.0,
                      betas_step_scale: Tensor | None = None, progress: Progress = NULL_PROGRESS, prefix: str = "pose") -> SequenceFit:
    """Pose optimization over the frames of a sequence in temporal batches.

    frames: the timeline frames to fit (default: every annotatable frame);
    betas (10,). With `betas_param`, betas are optimized jointly (shared by all
    batches, see `egopressure.fit.calibration`)."""
    T = len(source)
    ok, flags = annotatable_frames(source, init, cfg.render.min_views)
    todo = np.flatnonzero(ok) if frames is None else np.asarray([f for f in frames if ok[f]], dtype=np.int64)
    n = cfg.n_pca
    init_pca = init.pca(fitter.components, n)
    res = SequenceFit(np.full((T, 3), np.nan), np.full((T, n), np.nan), np.full((T, 3), np.nan),
                      np.full((T, 778, 3), np.nan), np.full((T, 21, 3), np.nan), np.full((T, 778, 3), np.nan),
                      np.full((T, len(LOSS_NAMES)), np.nan), np.zeros(T, bool), flags, 0, np.asarray(betas, float))
    betas_t = fitter.tensor(betas)
    prev: BatchResult | None = None
    second: BatchResult | None = None
    correction = np.zeros(3)
    step = 0
    batches = [todo[i:i + cfg.batch_size] for i in range(0, len(todo), cfg.batch_size)]
    for bi, fr in enumerate(batches):
        start = {"orient": init.full_pose[fr, :3], "pca": init_pca[fr], "transl": init.transl[fr] + correction}
        cands = []
        context = context_frames = None
        if prev is not None and cfg.warm_start:
            cands.append({"orient": np.repeat(prev.orient[-1:], len(fr), 0), "pca": np.repeat(prev.pca[-1:], len(fr), 0),
                          "transl": start["transl"]})
        if np.any(correction != 0):
            # init as it is: a batch whose correction is off (a diverged frame) must not carry it on
            cands.append({"orient": start["orient"], "pca": start["pca"], "transl": init.transl[fr]})
        if prev is not None:
            context, context_frames = prev.joints_tensor[-2:], prev.frames[-2:]
        r = pose_optimization(fitter, source, fr, betas_t, start, cfg, candidates=cands, context=context,
                              context_frames=context_frames,
                              iterations_factor=cfg.first_batch_iterations_factor if bi == 0 else 1.0,
                              betas_param=betas_param, betas_lr=betas_lr, betas_weight=betas_weight,
                              max_abs_beta=max_abs_beta, betas_step_scale=betas_step_scale, progress=progress,
                              step=step, prefix=prefix, revert_diverged=cfg.revert_diverged)
        step += r.steps
        # the median: robust to a frame the batch could not fit
        correction = np.median(r.transl - init.transl[fr], axis=0)
        if r.reverted is not None:
            res.flags[fr[r.reverted]] |= FLAG_REVERTED
        res.orient[fr], res.pca[fr], res.transl[fr] = r.orient, r.pca, r.transl
        res.vertices[fr], res.keypoints[fr], res.normals[fr] = r.vertices, r.keypoints, r.normals
        res.losses[fr] = np.stack([r.losses[k] for k in LOSS_NAMES], -1)
        res.has_annotation[fr] = True
        progress.advance(f"{prefix} frames", int(res.has_annotation.sum()), int(len(todo)))
        prev = r
        if bi == 1:
            second = r
    if cfg.backward_pass and len(batches) > 1:
        # β-calibration: the betas stay as the forward pass left them (a re-fit of a few frames
        # must not pull the shape every frame shares).
        fixed = betas_t if betas_param is None else betas_param.detach().clone()
        step += _backward_pass(fitter, source, init, init_pca, fixed, batches[0], second, res, cfg,
                               progress=progress, step=step, prefix=prefix)
    res.steps = step
    if betas_param is not None:
        res.betas = betas_param.detach().cpu().double().numpy()
    return res


__all__ = [
    "FLAG_BETAS_FALLBACK", "FLAG_FEW_VIEWS", "FLAG_NO_INIT", "FLAG_REVERTED", "Fitter", "LOSS_NAMES", "SequenceFit",
    "align_translation", "annotatable_frames", "optimize_sequence", "pose_optimization", "resolve_device",
]
