"""Shaders: `Fragments` -> images.

Every shader is called as `shader(fragments, faces, **inputs)` and returns
(B, N, H, W) for scalar images or (B, N, H, W, C) for features. sigma is in
pixels^2 (default: the rasterizer's `blur_sigma`; 0 = hard: D = 1 inside the
face and 0 outside). The coverage D of one fragment follows one of two edge
models:

- "softras" (SoftRas / PyTorch3D): D = sigmoid(-dists / sigma), 0.5 on the
  edge, > 0.5 inside. Inside a mesh whose faces are only a few pixels wide
  every pixel is near some face edge, so alpha stays a little below 1 there
  unless K is large or sigma small.
- "dibr" (DIB-R, the renderer the paper uses): D = 1 for a face that covers
  the pixel centre, exp(-d^2 / sigma) outside it: interiors are exactly
  opaque and gradients come from the pixels around the silhouette.

Blending modes of depth and features:

- "hard": the nearest fragment whose face covers the pixel centre (the
  z-buffer); gradients reach the vertices through the barycentrics and the
  interpolated depth (DIB-R's foreground), and the inputs (features,
  textures) at covered pixels.
- "soft": front-to-back compositing over the K fragments, weight of slot k
  w_k = D_k prod_{j in front of k} (1 - D_j), plus (1 - alpha) x background;
  gradients also reach the silhouette edges. Uses the "dibr" edge by default
  so that interiors are not mixed with the faces behind them.
"""

from __future__ import annotations

import math
from typing import Literal, Protocol

import torch
import torch.nn.functional as F
from torch import Tensor

from egopressure.render.fragments import Fragments
from egopressure.render.texture import interpolate_face_values, sample_texture_bilinear

BlendMode = Literal["hard", "soft"]
EdgeModel = Literal["softras", "dibr"]


class Shader(Protocol):
    def __call__(self, fragments: Fragments, faces: Tensor, **inputs) -> Tensor: ...


def _sigma(fragments: Fragments, sigma: float | None) -> float:
    s = fragments.blur_sigma if sigma is None else float(sigma)
    if s < 0 or not math.isfinite(s):
        raise ValueError(f"shader sigma must be a finite value >= 0 (pixels^2), got {s}")
    return s


def _check_edge(edge: str) -> str:
    if edge not in ("softras", "dibr"):
        raise ValueError(f"edge must be 'softras' or 'dibr', got {edge!r}")
    return edge


def edge_coverage(fragments: Fragments, sigma: float, edge: EdgeModel = "softras", *,
                  need_coverage: bool = True) -> tuple[Tensor | None, Tensor]:
    """Coverage D and log(1 - D) per slot, both (B, N, H, W, K); D = 0 and
    log(1 - D) = 0 for empty slots, log(1 - D) = -inf where D = 1. With
    `need_coverage=False` only log(1 - D) is computed (D is None)."""
    valid, dists = fragments.valid, fragments.dists
    zero = torch.zeros((), dtype=dists.dtype, device=dists.device)
    hit = fragments.inside & valid
    if sigma == 0:
        return (hit.to(dists.dtype) if need_coverage else None), torch.where(hit, -math.inf, zero)
    if _check_edge(edge) == "softras":
        # 1 - sigmoid(-d / s) = sigmoid(d / s): stable in log space.
        log_1m = torch.where(valid, F.logsigmoid(dists / sigma), zero)
        return (torch.where(valid, torch.sigmoid(-dists / sigma), zero) if need_coverage else None), log_1m
    # "dibr": opaque inside; outside exp(-d / s). Clamp so the unused branch
    # of `where` stays finite (its gradient is multiplied by 0).
    x = dists.clamp_min(1e-12) / sigma
    outside = valid & ~fragments.inside
    log_1m = torch.where(hit, -math.inf, torch.where(outside, torch.log(-torch.expm1(-x)), zero))
    if not need_coverage:
        return None, log_1m
    return torch.where(hit, 1.0, torch.where(outside, torch.exp(-x), zero)), log_1m


def compositing_weights(fragments: Fragments, sigma: float, edge: EdgeModel = "dibr") -> tuple[Tensor, Tensor]:
    """Front-to-back weights w_k = D_k prod_{j in front of k} (1 - D_j),
    (B, N, H, W, K), and the transmittance left for the background,
    (B, N, H, W).

    Faces that cover the pixel are in front of the blurred ones (DIB-R: a
    covered pixel shows its surface, only the pixels around the silhouette are
    soft; with the "dibr" edge a covered pixel gets exactly the z-buffer);
    within each group the nearer depth is in front (ties by slot). The
    weights do not depend on the slot order and are continuous when two
    depths cross."""
    d, log_1m = edge_coverage(fragments, sigma, edge)
    rest = torch.exp(log_1m.sum(-1))
    k = d.shape[-1]
    if k == 1:
        return d, rest
    z = torch.where(fragments.valid, fragments.zbuf.detach(), math.inf)
    g = (~fragments.inside).to(torch.int8)  # 0: covers the pixel, 1: blurred
    slot = torch.arange(k, device=z.device)
    zj, zk, gj, gk = z[..., None, :], z[..., :, None], g[..., None, :], g[..., :, None]
    # in_front[..., k, j]: slot j is in front of slot k.
    nearer = (zj < zk) | ((zj == zk) & (slot[None, :] < slot[:, None]))
    in_front = (gj < gk) | ((gj == gk) & nearer)
    t_before = torch.exp(torch.where(in_front, log_1m[..., None, :], 0.0).sum(-1))
    return d * t_before, rest


class SoftSilhouetteShader:
    """Soft silhouette alpha = 1 - prod_k (1 - D_k), (B, N, H, W) in [0, 1].

    sigma: pixels^2 (None: the rasterizer's `blur_sigma`; it should not
    exceed it, or faces the rasterizer dropped would have counted).
    edge: "softras" (D = sigmoid(-dists / sigma), the default) or "dibr"
    (covered pixels are 1, the falloff outside is exp(-d^2 / sigma))."""

    def __init__(self, sigma: float | None = None, edge: EdgeModel = "softras") -> None:
        self.sigma, self.edge = sigma, _check_edge(edge)

    def __call__(self, fragments: Fragments, faces: Tensor | None = None, **_) -> Tensor:
        _, log_1m = edge_coverage(fragments, _sigma(fragments, self.sigma), self.edge, need_coverage=False)
        return 1 - torch.exp(log_1m.sum(-1))


class HardSilhouetteShader:
    """1 where a face covers the pixel centre, else 0, (B, N, H, W); no gradient."""

    def __call__(self, fragments: Fragments, faces: Tensor | None = None, **_) -> Tensor:
        return (fragments.inside & fragments.valid).any(-1).to(fragments.zbuf.dtype)


class DepthShader:
    """Depth image (B, N, H, W) metres: camera z for pinhole views, height
    above the pad (-z_world) for the pad camera.

    mode "hard": the z-buffer (nearest covering face), `background` elsewhere.
    mode "soft": front-to-back composite of the K fragments' depths with
    coverage, plus (1 - alpha) x `background`; with background 0 it fades to
    0 across the soft edge."""

    def __init__(self, mode: BlendMode = "hard", background: float = 0.0, sigma: float | None = None,
                 edge: EdgeModel = "dibr") -> None:
        if mode not in ("hard", "soft"):
            raise ValueError(f"DepthShader: mode must be 'hard' or 'soft', got {mode!r}")
        self.mode, self.background, self.sigma, self.edge = mode, float(background), sigma, _check_edge(edge)

    def __call__(self, fragments: Fragments, faces: Tensor | None = None, **_) -> Tensor:
        if self.mode == "hard":
            first, covered = fragments.nearest_inside()
            z = torch.gather(fragments.zbuf, -1, first[..., None])[..., 0]
            return torch.where(covered, z, torch.full_like(z, self.background))
        w, rest = compositing_weights(fragments, _sigma(fragments, self.sigma), self.edge)
        z = torch.where(fragments.valid, fragments.zbuf, torch.zeros_like(fragments.zbuf))
        return (w * z).sum(-1) + rest * self.background


def _blend(fragments: Fragments, mode: BlendMode, sigma: float | None, edge: EdgeModel, background: float,
           channels: int, lookup) -> Tensor:
    """Shade with `lookup(face (Q,), bary (Q, 3), frame (Q,)) -> (Q, C)` at the
    hard pixels or every filled slot, then blend into (B, N, H, W, C)."""
    b, n, h, w, k = fragments.pix_to_face.shape
    dtype, device = fragments.zbuf.dtype, fragments.zbuf.device
    per_frame = n * h * w
    if mode == "hard":
        first, covered = fragments.nearest_inside()
        pix = covered.reshape(-1).nonzero().squeeze(1)  # (Q,) into B * N * H * W
        slot = pix * k + first.reshape(-1)[pix]
        vals = lookup(fragments.pix_to_face.reshape(-1)[slot], fragments.bary_coords.reshape(-1, 3)[slot],
                      pix // per_frame)
        out = torch.full((b * per_frame, channels), background, dtype=vals.dtype, device=device)
        return out.index_put((pix,), vals).reshape(b, n, h, w, channels)
    if mode != "soft":
        raise ValueError(f"mode must be 'hard' or 'soft', got {mode!r}")
    slot = (fragments.pix_to_face.reshape(-1) >= 0).nonzero().squeeze(1)
    vals = lookup(fragments.pix_to_face.reshape(-1)[slot], fragments.bary_coords.reshape(-1, 3)[slot],
                  slot // (per_frame * k))
    dense = torch.zeros((b * per_frame * k, channels), dtype=vals.dtype, device=device)
    dense = dense.index_put((slot,), vals).reshape(b, n, h, w, k, channels)
    wgt, rest = compositing_weights(fragments, _sigma(fragments, sigma), edge)
    return (wgt[..., None] * dense).sum(-2) + rest[..., None].to(dtype) * background


def _per_frame(x: Tensor, name: str, batch: int) -> Tensor:
    if x.shape[0] not in (1, batch):
        raise ValueError(f"{name} has batch {x.shape[0]}, expected 1 or the {batch} frames")
    return x


class FeatureShader:
    """Per-vertex features interpolated with the barycentrics, (B, N, H, W, C).

    features: (B or 1, V, C) or (V, C), here or per call (`features=`), e.g.
    vertex colours or vertex normals; `background` where nothing is drawn."""

    def __init__(self, features: Tensor | None = None, mode: BlendMode = "hard", background: float = 0.0,
                 sigma: float | None = None, edge: EdgeModel = "dibr") -> None:
        self.features, self.mode, self.background, self.sigma = features, mode, float(background), sigma
        self.edge = _check_edge(edge)

    def __call__(self, fragments: Fragments, faces: Tensor, features: Tensor | None = None, **_) -> Tensor:
        feats = self.features if features is None else features
        if feats is None:
            raise ValueError("FeatureShader: no per-vertex features given (features=(B, V, C))")
        if feats.ndim == 2:
            feats = feats[None]
        if feats.ndim != 3:
            raise ValueError(f"FeatureShader: features must be (B, V, C) or (V, C), got {tuple(feats.shape)}")
        b = fragments.pix_to_face.shape[0]
        feats = _per_frame(feats, "FeatureShader features", b)
        faces = torch.as_tensor(faces, device=feats.device).long()
        nv = feats.shape[1]

        def lookup(face, bary, frame):
            frame = frame if feats.shape[0] > 1 else torch.zeros_like(frame)
            vidx = faces[face]  # (Q, 3)
            vals = feats.reshape(-1, feats.shape[-1])[frame[:, None] * nv + vidx]  # (Q, 3, C)
            return interpolate_face_values(vals, bary.to(vals.dtype))

        return _blend(fragments, self.mode, self.sigma, self.edge, self.background, feats.shape[-1], lookup)


class TextureShader:
    """UV-mapped texture sampled bilinearly, (B, N, H, W, C): an appearance
    texture (C = 3) or the 224 x 224 pressure UV map (C = 1).

    uv: (Nuv, 2) texture coordinates (OBJ convention, see
    `egopressure.render.texture`); uv_faces: (F, 3) long, the uv indices of
    each mesh face; texture: (B or 1, C, Ht, Wt), here or per call
    (`texture=`). Differentiable w.r.t. the texture, the uv coordinates and,
    through the barycentrics, the vertices. An (Ht, Wt, C) image becomes a
    texture with `img.permute(2, 0, 1)[None]`."""

    def __init__(self, uv: Tensor, uv_faces: Tensor, texture: Tensor | None = None, mode: BlendMode = "hard",
                 background: float = 0.0, sigma: float | None = None, edge: EdgeModel = "dibr") -> None:
        if uv.ndim != 2 or uv.shape[-1] != 2:
            raise ValueError(f"TextureShader: uv must be (Nuv, 2), got {tuple(uv.shape)}")
        if uv_faces.ndim != 2 or uv_faces.shape[-1] != 3:
            raise ValueError(f"TextureShader: uv_faces must be (F, 3), got {tuple(uv_faces.shape)}")
        self.uv, self.uv_faces = uv, uv_faces.long()
        self.texture, self.mode, self.background, self.sigma = texture, mode, float(background), sigma
        self.edge = _check_edge(edge)

    def __call__(self, fragments: Fragments, faces: Tensor | None = None, texture: Tensor | None = None,
                 uv: Tensor | None = None, **_) -> Tensor:
        tex = self.texture if texture is None else texture
        uv = self.uv if uv is None else uv
        if tex is None:
            raise ValueError("TextureShader: no texture given (texture=(B or 1, C, Ht, Wt))")
        if tex.ndim != 4:
            raise ValueError(f"TextureShader: texture must be (B or 1, C, Ht, Wt), got {tuple(tex.shape)}")
        b = fragments.pix_to_face.shape[0]
        tex = _per_frame(tex, "TextureShader texture", b)
        uv_faces = self.uv_faces.to(uv.device)

        def lookup(face, bary, frame):
            face_uv = uv[uv_faces[face]]  # (Q, 3, 2)
            q_uv = interpolate_face_values(face_uv, bary.to(uv.dtype))
            return sample_texture_bilinear(tex, q_uv, frame if tex.shape[0] > 1 else None)

        return _blend(fragments, self.mode, self.sigma, self.edge, self.background, tex.shape[1], lookup)
