"""Brute-force rasterizer: every pixel against every face.

The reference for `MeshRasterizer`'s tile binning and its speed baseline (the
analogue of PyTorch3D's CPU path). It shares the face setup and the
differentiable evaluation with the tiled rasterizer and replaces only the
candidate search: each pixel tests all F faces of its image, in chunks of
pixels so that memory stays bounded. Same inputs, same `Fragments`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from egopressure.render.cameras import Cameras
from egopressure.render.face_selection import Selection, empty_selection, pick_slots
from egopressure.render.face_setup import PAD_EDGE, FaceSetup, RasterSettings, setup_faces
from egopressure.render.fragments import Fragments
from egopressure.render.rasterize import evaluate_fragments


def select_brute_force(setup: FaceSetup, settings: RasterSettings) -> Selection:
    """The K slots of every pixel (see `pick_slots`), testing all faces."""
    h, w = setup.image_size
    k, r = settings.faces_per_pixel, settings.blur_radius
    device = setup.coef.device
    out = empty_selection(setup, k, device)
    f_count = setup.num_faces
    if f_count == 0:
        return out
    pixels = h * w
    chunk = max(1, settings.max_pairs_per_chunk // f_count)
    coef = setup.coef[:-1].reshape(setup.num_images, f_count, 4, 3)
    pad = setup.coef.shape[0] - 1
    for img in range(setup.num_images):
        # Culled faces get the padding row, which covers nothing.
        ids = torch.arange(img * f_count, (img + 1) * f_count, device=device)
        cand = torch.where(setup.valid[img], ids, torch.full_like(ids, pad))
        local = torch.arange(f_count, device=device)
        box = setup.bbox[cand]  # (F, 4)
        offset = setup.key_offset[cand][None, :]
        cf = torch.where(setup.valid[img][:, None, None], coef[img], setup.coef[pad]).permute(1, 2, 0)  # (4, 3, F)
        for s in range(0, pixels, chunk):
            p = torch.arange(s, min(s + chunk, pixels), device=device)
            x = (p % w).to(cf.dtype)[:, None] + 0.5
            y = (p // w).to(cf.dtype)[:, None] + 0.5
            val = cf[:, 0, None, :] * x + cf[:, 1, None, :] * y + cf[:, 2, None, :]  # (4, P, F)
            col, row = (p % w)[:, None], (p // w)[:, None]
            in_box = (col >= box[:, 0]) & (col <= box[:, 1]) & (row >= box[:, 2]) & (row <= box[:, 3])
            val[0] = torch.where(in_box, val[0], torch.full_like(val[0], PAD_EDGE))
            face, inside = pick_slots(val, offset, local[None, :], k, r)
            out.face[img * pixels + p] = face
            out.inside[img * pixels + p] = inside
    return out


class BruteForceMeshRasterizer:
    """`MeshRasterizer` without tiles: O(pixels x faces). Same call and result."""

    def __init__(self, settings: RasterSettings | None = None) -> None:
        self.settings = settings or RasterSettings()

    def select(self, setup: FaceSetup) -> Selection:
        return select_brute_force(setup, self.settings)

    def __call__(self, verts: Tensor, faces: Tensor, cameras: Cameras) -> Fragments:
        setup = setup_faces(verts, faces, cameras, self.settings)
        with torch.no_grad():
            selection = self.select(setup)
        return evaluate_fragments(setup, selection, self.settings.blur_sigma)
