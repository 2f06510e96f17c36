"""The render objective L_R over the static views (paper, supplementary eq.
render_loss) and its renderers.

`RenderObjective.render` draws the hand of B frames into the B x 7 crops of
a `FrameViews` in one rasterization: a soft silhouette R_M (DIB-R: opaque
inside faces, exp(-d^2 / sigma) outside), a soft depth R_D (the same
coverage times the depth, 0 behind) and the appearance R_F (the shared
texture, sampled through the hand's UV map, composited the same way). With
depth culling the fragments at or behind the pre-rendered obstacle depth D_o
are removed first, which cuts all three (M_dc = 1[D_o > R_D]).

`RenderObjective.losses` gives L_M, L_A, L_D per (frame, view);
`render_loss` combines them: sum_views (lambda_M L_M + lambda_A L_A +
lambda_D L_D) / number of usable views, per frame (a mean over the views
rather than the paper's sum, so that weights do not depend on how many
views a frame has).

`evaluate_hard` renders hard silhouettes and depth (no blur) for the QA's
L_M / L_D, as the paper's "Losses by Stages" table.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from egopressure.fit.config import RenderObjectiveConfig
from egopressure.fit.losses import appearance_loss, depth_volumetric_iou_loss, mask_iou_loss
from egopressure.fit.observations import FrameViews
from egopressure.hand.model import HandModel
from egopressure.render.face_setup import RasterSettings
from egopressure.render.facebox import FaceBoxRasterizer
from egopressure.render.obstacles import cull_fragments
from egopressure.render.shaders import DepthShader, HardSilhouetteShader, SoftSilhouetteShader, TextureShader


class RenderObjective:
    """L_R and the renderers for one hand model (see the module docstring)."""

    def __init__(self, cfg: RenderObjectiveConfig, model: HandModel, device=None, dtype=torch.float32):
        self.cfg = cfg
        self.device = torch.device(device or "cpu")
        self.dtype = dtype
        self.faces = torch.as_tensor(np.array(model.faces), dtype=torch.long, device=self.device)
        if not model.has_uv:
            raise ValueError(f"hand model {model.name!r} has no UV layout: the appearance and pressure textures need one")
        self.uv = torch.as_tensor(np.array(model.uv_coords), dtype=dtype, device=self.device)
        self.uv_faces = torch.as_tensor(np.array(model.uv_faces), dtype=torch.long, device=self.device)
        self.soft = FaceBoxRasterizer(RasterSettings(faces_per_pixel=1, blur_sigma=cfg.blur_sigma, blur_eps=cfg.blur_eps,
                                                     cull_backfaces=True, check_inputs=False))
        self.hard = FaceBoxRasterizer(RasterSettings(faces_per_pixel=1, cull_backfaces=True, check_inputs=False))
        self._mask = SoftSilhouetteShader(edge="dibr")
        self._depth = DepthShader(mode="soft", edge="dibr", background=0.0)
        self._rgb = TextureShader(self.uv, self.uv_faces, mode="soft", edge="dibr")

    def init_texture(self, views: FrameViews) -> Tensor:
        """(1, 3, t, t) appearance texture, filled with the mean colour of the
        masked observations of the batch."""
        w = views.mask * views.valid[..., None, None].to(views.mask.dtype)
        mean = (views.image * w[..., None]).sum((0, 1, 2, 3)) / w.sum().clamp_min(1.0)
        t = self.cfg.texture_size
        return mean.reshape(1, 3, 1, 1).expand(1, 3, t, t).clone()

    def render(self, verts: Tensor, views: FrameViews, texture: Tensor | None = None) -> dict[str, Tensor]:
        """verts (B, 778, 3) world metres -> {"mask", "depth"} (B, N, S, S)
        and, with `texture` (1, 3, t, t), "rgb" (B, N, S, S, 3)."""
        frags = self.soft(verts, self.faces, views.cameras())
        if views.obstacle is not None:
            frags = cull_fragments(frags, views.obstacle)
        out = {"mask": self._mask(frags, self.faces), "depth": self._depth(frags, self.faces)}
        if texture is not None:
            out["rgb"] = self._rgb(frags, self.faces, texture=texture.clamp(0.0, 1.0))
        return out

    def losses(self, rendered: dict[str, Tensor], views: FrameViews) -> dict[str, Tensor]:
        """L_M, L_D and (if rendered) L_A per (frame, view), (B, N) each; 0 at unusable views."""
        v = views.valid.to(rendered["mask"].dtype)
        out = {"L_M": mask_iou_loss(rendered["mask"], views.mask) * v,
               "L_D": depth_volumetric_iou_loss(rendered["depth"], views.depth, views.depth_valid) * v}
        if "rgb" in rendered:
            out["L_A"] = appearance_loss(rendered["rgb"], views.image) * v
        return out

    def render_loss(self, losses: dict[str, Tensor], views: FrameViews, weights: dict[str, float] | None = None) -> Tensor:
        """L_R per frame, (B,): the weighted losses averaged over usable views.
        `weights` overrides lambda_M / lambda_A / lambda_D (keys "L_M", "L_A", "L_D")."""
        w = {"L_M": self.cfg.weight_mask, "L_A": self.cfg.weight_appearance, "L_D": self.cfg.weight_depth}
        w.update(weights or {})
        n = views.valid.sum(-1).clamp_min(1).to(losses["L_M"].dtype)
        total = sum(w[k] * losses[k] for k in losses if w.get(k, 0.0) > 0)
        if not torch.is_tensor(total):
            return losses["L_M"].new_zeros(losses["L_M"].shape[0])
        return total.sum(-1) / n

    @torch.no_grad()
    def evaluate_hard(self, verts: Tensor, views: FrameViews) -> dict[str, Tensor]:
        """QA metrics with hard rendering: L_M = 1 - IoU(hard silhouette,
        mask > 0.5), L_D on the hard depth; (B, N) each, NaN at unusable views.
        Also returns "mask" and "depth" (B, N, S, S) and "faces" (B, N, S, S)
        long, the visible face per pixel (-1 none)."""
        frags = self.hard(verts, self.faces, views.cameras())
        if views.obstacle is not None:
            frags = cull_fragments(frags, views.obstacle)
        sil = HardSilhouetteShader()(frags, self.faces)
        depth = DepthShader(mode="hard")(frags, self.faces)
        target = (views.mask > 0.5).to(sil.dtype)
        lm = mask_iou_loss(sil, target)
        ld = depth_volumetric_iou_loss(depth, views.depth, views.depth_valid)
        nan = torch.full_like(lm, float("nan"))
        first, covered = frags.nearest_inside()
        face = torch.gather(frags.pix_to_face, -1, first[..., None])[..., 0]
        face = torch.where(covered, face, torch.full_like(face, -1))
        return {"L_M": torch.where(views.valid, lm, nan), "L_D": torch.where(views.valid, ld, nan), "mask": sil,
                "depth": depth, "faces": face}


def visible_vertices(face_ids: Tensor, faces: Tensor, num_vertices: int) -> Tensor:
    """(B, N, V) bool: vertices of the faces seen at any pixel, from the hard
    render's visible face per pixel `face_ids` (B, N, S, S) long (-1 none)."""
    b, n = face_ids.shape[:2]
    out = torch.zeros(b * n, num_vertices, dtype=torch.bool, device=face_ids.device)
    flat = face_ids.reshape(b * n, -1)
    for i in range(b * n):
        f = flat[i][flat[i] >= 0].unique()
        if f.numel():
            out[i, faces[f].reshape(-1)] = True
    return out.reshape(b, n, num_vertices)


__all__ = ["RenderObjective", "visible_vertices"]
