"""Interpolation of per-vertex attributes and bilinear UV texture sampling.

UV convention (OBJ, as MANO_UV_*.obj): u in [0, 1] left -> right, v in
[0, 1] bottom -> top; texel (row i, col j) of a (C, Ht, Wt) texture has its
centre at u = (j + 0.5) / Wt, v = 1 - (i + 0.5) / Ht, so texture row 0 is the
top (v = 1), as the image is stored. Lookups outside [0, 1] clamp to the
border texels.
"""

from __future__ import annotations

import torch
from torch import Tensor


def sample_texture_bilinear(texture: Tensor, uv: Tensor, batch_index: Tensor | None = None) -> Tensor:
    """Bilinear texture lookup, differentiable w.r.t. `texture` and `uv`.

    texture: (Bt, C, Ht, Wt); uv: (Q, 2) in [0, 1] (see the module doc);
    batch_index: (Q,) long, which of the Bt textures each lookup reads
    (None: all read texture 0). Returns (Q, C).
    """
    if texture.ndim != 4:
        raise ValueError(f"texture must be (B or 1, C, Ht, Wt), got {tuple(texture.shape)}")
    bt, c, ht, wt = texture.shape
    if uv.ndim != 2 or uv.shape[-1] != 2:
        raise ValueError(f"uv must be (Q, 2), got {tuple(uv.shape)}")
    uv = uv.to(texture.dtype)
    # Continuous texel coordinates with texel centres at integers.
    tx = (uv[:, 0] * wt - 0.5).clamp(0, wt - 1)
    ty = ((1 - uv[:, 1]) * ht - 0.5).clamp(0, ht - 1)
    x0 = tx.detach().floor().clamp(max=wt - 2 if wt > 1 else 0)
    y0 = ty.detach().floor().clamp(max=ht - 2 if ht > 1 else 0)
    fx, fy = (tx - x0)[:, None], (ty - y0)[:, None]
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp(max=wt - 1), (y0 + 1).clamp(max=ht - 1)
    flat = texture.permute(0, 2, 3, 1).reshape(bt * ht * wt, c)  # texel-major for row gathers
    base = 0 if batch_index is None else batch_index.long() * (ht * wt)
    at = lambda yy, xx: flat[base + yy * wt + xx]  # noqa: E731
    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bottom = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    return top * (1 - fy) + bottom * fy


def interpolate_face_values(values: Tensor, bary: Tensor) -> Tensor:
    """Barycentric blend: values (Q, 3, C) at the face's vertices, bary
    (Q, 3) -> (Q, C)."""
    return torch.einsum("qvc,qv->qc", values, bary)
