"""`Fragments`: what the rasterizer hands to the shaders."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor


@dataclass(frozen=True)
class Fragments:
    """Per pixel, K faces of B frames x N views.

    Slot order: first the faces that cover the pixel centre (`inside`),
    nearest in depth first, so slot 0 is the z-buffer wherever the pixel is
    covered; then (soft rasterization) the faces within the blur radius that
    do not cover it, nearest to the pixel in the image first. Empty slots have
    `pix_to_face == -1` and -1 in every other field; mask with
    `pix_to_face >= 0` (after depth culling empty slots can sit between
    filled ones).

    Fields:
        pix_to_face: (B, N, H, W, K) long, face index into the (F, 3) faces of
            the mesh, -1 = empty.
        zbuf: (B, N, H, W, K) camera depth of the face at the pixel, metres
            (camera z for pinhole views, -z_world for the pad camera); for a
            face that does not cover the pixel, the depth at its clamped
            point (see bary_coords).
        bary_coords: (B, N, H, W, K, 3) barycentric weights of the face's
            vertices at the pixel, perspective-correct for pinhole views; for a
            pixel outside the face (soft mode) those of the clamped point
            (weights clipped at 0 and renormalised).
        dists: (B, N, H, W, K) signed squared distance, pixels^2, from the
            pixel centre to the face's boundary in the image: negative inside,
            positive outside (PyTorch3D's convention).
        inside: (B, N, H, W, K) bool, the pixel centre lies in the face
            (dists <= 0); False for empty slots.
        blur_sigma: the rasterizer's `blur_sigma` (pixels^2), the default
            width of the soft silhouette.
        is_perspective: whether depth was interpolated perspective-correctly.

    `zbuf`, `bary_coords` and `dists` carry gradients to the vertices.
    """

    pix_to_face: Tensor
    zbuf: Tensor
    bary_coords: Tensor
    dists: Tensor
    inside: Tensor
    blur_sigma: float = 0.0
    is_perspective: bool = True

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) pixels."""
        return tuple(self.pix_to_face.shape[2:4])

    @property
    def faces_per_pixel(self) -> int:
        return self.pix_to_face.shape[-1]

    @property
    def valid(self) -> Tensor:
        """(B, N, H, W, K) bool, the slot holds a face."""
        return self.pix_to_face >= 0

    def nearest_inside(self) -> tuple[Tensor, Tensor]:
        """The nearest slot whose face covers the pixel centre (the hard
        z-buffer): slot index (B, N, H, W) long and `covered` (B, N, H, W) bool
        (False where no face covers the pixel; the index is then 0)."""
        inside = self.inside
        covered = inside.any(dim=-1)
        first = torch.argmax(inside.to(torch.uint8), dim=-1)
        return first, covered

    def masked(self, keep: Tensor) -> "Fragments":
        """The same fragments with the slots where `keep` (B, N, H, W, K) bool
        is False emptied (used by depth culling)."""
        keep = keep & self.valid
        minus1 = lambda t: torch.where(keep, t, torch.full_like(t, -1))  # noqa: E731
        return replace(
            self,
            pix_to_face=minus1(self.pix_to_face),
            zbuf=minus1(self.zbuf),
            bary_coords=torch.where(keep[..., None], self.bary_coords, torch.full_like(self.bary_coords, -1)),
            dists=minus1(self.dists),
            inside=self.inside & keep,
        )
