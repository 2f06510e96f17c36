"""Pressure between the hand's UV map and the image, through the differentiable
renderer (`egopressure.render`): PressureFormer's L_p, its image-plane
prediction, and the UV baking of image-projected baselines.

The contact side of a hand pressing a surface faces away from the camera. As
in the paper, the mesh is rendered with its depth axis inverted so that the
z-buffer keeps, per pixel, the face *farthest* from the camera: in the crop
camera's frame each vertex p = (x, y, z) becomes

    p' = p * z' / z,   z' = z_min + z_max - z      (per mesh)

which projects to the same pixel (x'/z' = x/z) with the depth order reversed.
`far_side_fragments` rasterizes that (hard z-buffer, K = 1), and

- `render_uv_pressure(texture, vertices, K)` samples a UV texture (e.g.
  softmax(U_pred), (B, C, 224, 224)) at the far-side surface: (B, C, H, W)
  and the coverage (B, H, W) - differentiable in the texture (L_p's gradient
  reaches U_pred);
- `pressure_former_render_fn` is the `render_fn` of `PressureFormerLoss`: the
  rendered class probabilities with uncovered pixels as class 0
  (`composite_no_pressure_background`);
- `bake_image_pressure(pressure, vertices, K)` goes the other way (paper,
  Fig. "projecting the image-based pressure map onto the UV map"): every
  covered texel's surface point (its face and barycentrics, `UVScatter`'s
  tables) is projected into the image; where it lies on the far side (within
  `tol_m` of the far-side depth at that pixel) the image pressure is sampled
  there (bilinear), elsewhere the texel gets 0.

Vertices are in the crop camera's frame (metres), K (B, 3, 3) the crop
intrinsics (`PressureDataset` gives both), identity extrinsics.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from egopressure.hand.uv import UVLayout, UVScatter
from egopressure.learn.models.losses import composite_no_pressure_background
from egopressure.render import (
    DepthShader,
    HardSilhouetteShader,
    MeshRasterizer,
    PinholeCameras,
    RasterSettings,
    Renderer,
    TextureShader,
)


def hand_uv_layout(side: str = "right", hand_model: str = "synthetic") -> UVLayout:
    """The hand model's UV layout (the right hand's; the left model mirrors the
    right with the same vertices and UV coordinates, so one layout serves both
    - "left-hand UV maps in the right-hand format", as in the paper)."""
    from egopressure.hand.loader import load_hand_model

    m = load_hand_model(hand_model, side)
    if not m.has_uv:
        raise ValueError(f"hand model {m.name!r} has no UV layout")
    return UVLayout(np.asarray(m.uv_coords), np.asarray(m.uv_faces), np.asarray(m.faces), m.num_vertices)


def invert_depth(vertices: Tensor) -> tuple[Tensor, Tensor]:
    """(B, V, 3) camera-frame vertices -> the depth-inverted vertices (B, V, 3)
    and the per-mesh z_min + z_max (B, 1) (see the module docstring)."""
    z = vertices[..., 2]
    zsum = (z.amin(dim=1, keepdim=True) + z.amax(dim=1, keepdim=True)).detach()
    zp = zsum - z
    return vertices * (zp / z.clamp(min=1e-6))[..., None], zsum


class HandPressureRenderer:
    """Far-side rendering of a hand mesh in crop cameras (see the module docstring).

    Args:
        layout: the mesh's UV layout.
        image_size: (H, W) of the crops.
        uv_size: S of the UV maps (224).
        tol_m: far-side tolerance of `bake_image_pressure`, metres.
    """

    def __init__(self, layout: UVLayout, image_size: tuple[int, int], uv_size: int = 224, tol_m: float = 0.004):
        self.layout = layout
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.faces = torch.as_tensor(np.array(layout.faces, np.int64))
        uv = torch.as_tensor(np.array(layout.uv_coords, np.float32))
        uv_faces = torch.as_tensor(np.array(layout.uv_faces, np.int64))
        self.rasterizer = MeshRasterizer(RasterSettings(faces_per_pixel=1))
        self.renderer = Renderer(self.rasterizer, {"uv": TextureShader(uv, uv_faces), "alpha": HardSilhouetteShader(),
                                                   "depth": DepthShader()})
        self.scatter = UVScatter(layout, uv_size)
        self.tol_m = float(tol_m)

    def _cameras(self, K: Tensor) -> PinholeCameras:
        b = K.shape[0]
        eye = torch.eye(3, dtype=K.dtype, device=K.device).expand(b, 1, 3, 3)
        return PinholeCameras(K[:, None], eye, torch.zeros(b, 1, 3, dtype=K.dtype, device=K.device), self.image_size)

    def render_uv_pressure(self, texture: Tensor, vertices: Tensor, K: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Sample `texture` (B, C, S, S) at the far side of the meshes.

        Returns (image (B, C, H, W), coverage (B, H, W) in {0, 1}, far-side
        camera depth (B, H, W) metres, 0 where uncovered)."""
        verts = vertices.to(texture.dtype)
        inv, zsum = invert_depth(verts)
        out = self.renderer(inv, self.faces.to(verts.device), self._cameras(K.to(texture.dtype)),
                            uv={"texture": texture})
        img = out["uv"][:, 0].permute(0, 3, 1, 2)
        alpha = out["alpha"][:, 0]
        depth = torch.where(alpha > 0, zsum[..., None] - out["depth"][:, 0], torch.zeros_like(alpha))
        return img, alpha, depth

    def render_probabilities(self, uv_logits: Tensor, vertices: Tensor, K: Tensor) -> Tensor:
        """P_pred: softmax(U_pred) (B, C, S, S) rendered on the far side, uncovered
        pixels composited as class 0 ("no pressure"): (B, C, H, W) probabilities."""
        probs = torch.softmax(uv_logits, dim=1)
        img, alpha, _ = self.render_uv_pressure(probs, vertices, K)
        return composite_no_pressure_background(img, alpha)

    @torch.no_grad()
    def bake_image_pressure(self, pressure: Tensor, vertices: Tensor, K: Tensor) -> Tensor:
        """Image pressure (B, H, W) kPa -> UV pressure (B, S, S) kPa through the
        far side of the meshes (B, V, 3) (0 on texels not on the far side)."""
        b = pressure.shape[0]
        verts = vertices.to(torch.float32)
        Kf = K.to(torch.float32)
        dummy = torch.zeros(b, 1, 2, 2, device=verts.device)
        _, alpha, far = self.render_uv_pressure(dummy, verts, Kf)
        sc = self.scatter.to(verts.device)
        tv, tw = sc.texel_vertices, sc.texel_weights                       # (S*S, 3)
        pts = (verts[:, tv] * tw[None, ..., None]).sum(2)                 # (B, S*S, 3)
        z = pts[..., 2].clamp(min=1e-6)
        u = Kf[:, None, 0, 0] * pts[..., 0] / z + Kf[:, None, 0, 2]
        v = Kf[:, None, 1, 1] * pts[..., 1] / z + Kf[:, None, 1, 2]
        h, w = self.image_size
        grid = torch.stack([(u + 0.5) / w * 2 - 1, (v + 0.5) / h * 2 - 1], -1)[:, None]  # align_corners=False
        sample = lambda img: F.grid_sample(img[:, None].float(), grid, mode="bilinear", padding_mode="zeros",
                                           align_corners=False)[:, 0, 0]  # noqa: E731
        p = sample(pressure)
        # nearest-pixel far depth (bilinear would mix covered and empty pixels at the silhouette)
        col = (u.round().long()).clamp(0, w - 1)
        row = (v.round().long()).clamp(0, h - 1)
        inside = (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
        idx = row * w + col
        far_at = torch.gather(far.flatten(1), 1, idx)
        cov_at = torch.gather(alpha.flatten(1), 1, idx)
        on_far = inside & (cov_at > 0) & ((z - far_at).abs() <= self.tol_m)
        on_far &= sc.valid_texels.flatten()[None]
        out = torch.where(on_far, p, torch.zeros_like(p))
        return out.reshape(b, sc.size, sc.size)


def pressure_former_render_fn(renderer: HandPressureRenderer):
    """`PressureFormerLoss(render_fn=...)`: (model output, batch) -> P_pred
    (B, 9, H, W) probabilities on the batch's crops ("vertices", "K")."""

    def render_fn(out, batch: Mapping[str, Tensor]) -> Tensor:
        return renderer.render_probabilities(out.uv_logits, batch["vertices"], batch["K"])

    return render_fn


__all__ = ["HandPressureRenderer", "hand_uv_layout", "invert_depth", "pressure_former_render_fn"]
