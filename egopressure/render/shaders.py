"""Shaders: `Fragments` -> images.

Every shader is called as `shader(fragments, faces, **inputs)` and returns
(B, N, H, W) for scalar images or (B, N, H, W, C) for features. Coverage of
a fragment is the soft edge D = sigmoid(-dists / sigma) (SoftRas / PyTorch3D),
with sigma in pixels^2 (default: the rasterizer's `blur_sigma`; 0 = hard, D =
1 inside the face and 0 outside).

Blending modes of depth and features:

- "hard": the nearest fragment whose face covers the pixel centre (the
  z-buffer); gradients reach the vertices through the barycentrics and the
  interpolated depth (DIB-R's foreground), and the inputs (features,
  textures) at covered pixels.
- "soft": front-to-back compositing over the K fragments, weight of slot k
  w_k = D_k prod_{j<k} (1 - D_j), plus (1 - alpha) x background; gradients
  also reach the silhouette edges.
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


class Shader(Protocol):
    def __call__(self, fragments: Fragments, faces: Tensor, **inputs) -> Tensor: ...


def _sigma(fragments: Fragments, sigma: float | None) -> float:
    s = fragments.blur_sigma if sigma is None else float(sigma)
    if s < 0 or not math.isfinite(s):
        raise ValueError(f"shader sigma must be a finite value >= 0 (pixels^2), got {s}")
    return s


def log_transmittance(fragments: Fragments, sigma: float) -> Tensor:
    """log(1 - D) per slot, (B, N, H, W, K); 0 for empty slots, -inf where a
    hard (sigma = 0) face covers the pixel."""
    valid = fragments.valid
    if sigma == 0:
        hit = fragments.inside & valid
        return torch.where(hit, -math.inf, 0.0).to(fragments.zbuf.dtype)
    # 1 - sigmoid(-d / s) = sigmoid(d / s): stable in log space.
    return torch.where(valid, F.logsigmoid(fragments.dists / sigma), torch.zeros_like(fragments.dists))


def coverage(fragments: Fragments, sigma: float) -> Tensor:
    """D per slot, (B, N, H, W, K) in [0, 1]; 0 for empty slots."""
    if sigma == 0:
        return (fragments.inside & fragments.valid).to(fragments.zbuf.dtype)
    return torch.where(fragments.valid, torch.sigmoid(-fragments.dists / sigma), torch.zeros_like(fragments.dists))


def compositing_weights(fragments: Fragments, sigma: float) -> tuple[Tensor, Tensor]:
    """Front-to-back weights w_k = D_k prod_{j<k}(1 - D_j), (B, N, H, W, K),
    and the transmittance left for the background, (B, N, H, W)."""
    log_t = log_transmittance(fragments, sigma)
    if sigma == 0:  # exact for the hard case, where log_t is 0 or -inf
        d = coverage(fragments, sigma)
        before = torch.cumsum(d, dim=-1) - d
        w = d * (before == 0)
        return w, 1 - w.sum(-1)
    cum = torch.cumsum(log_t, dim=-1)
    t_before = torch.exp(F.pad(cum[..., :-1], (1, 0)))  # exclusive product of (1 - D_j)
    w = coverage(fragments, sigma) * t_before
    return w, torch.exp(cum[..., -1])


class SoftSilhouetteShader:
    """Soft silhouette alpha = 1 - prod_k (1 - D_k), (B, N, H, W) in [0, 1].

    sigma: pixels^2 (None: the rasterizer's `blur_sigma`; it should not
    exceed it, or faces the rasterizer dropped would have counted)."""

    def __init__(self, sigma: float | None = None) -> None:
        self.sigma = sigma

    def __call__(self, fragments: Fragments, faces: Tensor | None = None, **_) -> Tensor:
        s = _sigma(fragments, self.sigma)
        if s == 0:
            return (fragments.inside & fragments.valid).any(-1).to(fragments.zbuf.dtype)
        return 1 - torch.exp(log_transmittance(fragments, s).sum(-1))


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

    def __init__(self, mode: BlendMode = "hard", background: float = 0.0, sigma: float | None = None) -> None:
        if mode not in ("hard", "soft"):
            raise ValueError(f"DepthShader: mode must be 'hard' or 'soft', got {mode!r}")
        self.mode, self.background, self.sigma = mode, float(background), sigma

    def __call__(self, fragments: Fragments, faces: Tensor | None = None, **_) -> Tensor:
        if self.mode == "hard":
            first, covered = fragments.nearest_inside()
            z = torch.gather(fragments.zbuf, -1, first[..., None])[..., 0]
            return torch.where(covered, z, torch.full_like(z, self.background))
        w, rest = compositing_weights(fragments, _sigma(fragments, self.sigma))
        z = torch.where(fragments.valid, fragments.zbuf, torch.zeros_like(fragments.zbuf))
        return (w * z).sum(-1) + rest * self.background


def _blend(fragments: Fragments, mode: BlendMode, sigma: float | None, background: float, channels: int,
           lookup) -> Tensor:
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
    wgt, rest = compositing_weights(fragments, _sigma(fragments, sigma))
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
                 sigma: float | None = None) -> None:
        self.features, self.mode, self.background, self.sigma = features, mode, float(background), sigma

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

        return _blend(fragments, self.mode, self.sigma, self.background, feats.shape[-1], lookup)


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
                 background: float = 0.0, sigma: float | None = None) -> None:
        if uv.ndim != 2 or uv.shape[-1] != 2:
            raise ValueError(f"TextureShader: uv must be (Nuv, 2), got {tuple(uv.shape)}")
        if uv_faces.ndim != 2 or uv_faces.shape[-1] != 3:
            raise ValueError(f"TextureShader: uv_faces must be (F, 3), got {tuple(uv_faces.shape)}")
        self.uv, self.uv_faces = uv, uv_faces.long()
        self.texture, self.mode, self.background, self.sigma = texture, mode, float(background), sigma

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

        return _blend(fragments, self.mode, self.sigma, self.background, tex.shape[1], lookup)
