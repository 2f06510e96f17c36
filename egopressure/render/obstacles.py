"""Depth culling against scene obstacles (paper, supplementary "Depth
Culling"): the pad and its pedestal can hide parts of the hand from some
static views. Their depth D_o is pre-rendered per view; hand pixels are kept
where D_o > rendered depth, i.e. the mask M_dc = 1[D_o > R_D] cuts the
rendered mask, depth and appearance to the hand parts in front of them.

Obstacles are axis-aligned boxes in the world frame (metres, +z down through
the pad), given by their extents: e.g. the pad body from its top at z = 0 to
its thickness, the pedestal below it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from egopressure.render.cameras import Cameras
from egopressure.render.face_setup import RasterSettings
from egopressure.render.fragments import Fragments
from egopressure.render.rasterize import MeshRasterizer
from egopressure.render.shaders import DepthShader

# Corner c of a box is (x, y, z) = (max if bit 0 else min, bit 1, bit 2).
_BOX_FACES = (
    (0, 2, 3), (0, 3, 1),  # z = min
    (4, 5, 7), (4, 7, 6),  # z = max
    (0, 1, 5), (0, 5, 4),  # y = min
    (2, 6, 7), (2, 7, 3),  # y = max
    (0, 4, 6), (0, 6, 2),  # x = min
    (1, 3, 7), (1, 7, 5),  # x = max
)
"""Triangles of a box, counter-clockwise seen from outside (outward normals)."""


def box_mesh(boxes: Tensor) -> tuple[Tensor, Tensor]:
    """Triangle meshes of axis-aligned boxes.

    boxes: (M, 2, 3) world metres, [min corner, max corner] per box (or (2, 3)
    for one). Returns verts (8 M, 3) and faces (12 M, 3) long, outward
    normals."""
    boxes = torch.as_tensor(boxes)
    if boxes.ndim == 2:
        boxes = boxes[None]
    if boxes.ndim != 3 or boxes.shape[1:] != (2, 3):
        raise ValueError(f"boxes must be (M, 2, 3) [min corner, max corner] in metres, got {tuple(boxes.shape)}")
    if not boxes.dtype.is_floating_point:
        boxes = boxes.to(torch.get_default_dtype())
    if (boxes[:, 1] < boxes[:, 0]).any():
        raise ValueError("boxes: a max corner is below its min corner")
    bits = torch.tensor([[(c >> i) & 1 for i in range(3)] for c in range(8)], device=boxes.device)
    corners = torch.where(bits.bool()[None], boxes[:, 1, None, :], boxes[:, 0, None, :])  # (M, 8, 3)
    faces = torch.tensor(_BOX_FACES, dtype=torch.long, device=boxes.device)
    offsets = 8 * torch.arange(boxes.shape[0], device=boxes.device)
    return corners.reshape(-1, 3), (faces[None] + offsets[:, None, None]).reshape(-1, 3)


def render_obstacle_depth(boxes: Tensor, cameras: Cameras, tile_size: int = 16) -> Tensor:
    """Depth D_o of the boxes in every view, (B or 1, N, H, W) metres (the
    cameras' leading dims; 1 for views shared by all frames), +inf where no
    obstacle is seen. Not differentiable (a pre-render)."""
    verts, faces = box_mesh(boxes)
    batch = cameras.batch_shape[0] if len(cameras.batch_shape) == 2 else 1
    verts = verts.expand(batch, -1, -1)
    with torch.no_grad():
        fragments = MeshRasterizer(RasterSettings(faces_per_pixel=1, tile_size=tile_size))(verts, faces, cameras)
        return DepthShader(background=math.inf)(fragments, faces)


def depth_culling_mask(rendered_depth: Tensor, obstacle_depth: Tensor) -> Tensor:
    """M_dc = 1[D_o > R_D]: 1 where the rendered surface is in front of the
    obstacles, (B, N, H, W) in the rendered depth's dtype (no gradient).

    rendered_depth: (B, N, H, W) metres (a background of 0 is kept);
    obstacle_depth: (B or 1, N, H, W) metres, +inf where there is none."""
    if obstacle_depth.shape[-3:] != rendered_depth.shape[-3:]:
        raise ValueError(f"obstacle_depth {tuple(obstacle_depth.shape)} does not match the rendered depth "
                         f"{tuple(rendered_depth.shape)} in (N, H, W)")
    return (obstacle_depth > rendered_depth.detach()).to(rendered_depth.dtype)


def cull_fragments(fragments: Fragments, obstacle_depth: Tensor) -> Fragments:
    """Remove the fragments at or behind the obstacles (zbuf >= D_o), so that
    every shader sees only the hand parts in front of them.

    obstacle_depth: (B or 1, N, H, W) metres."""
    b, n, h, w, _ = fragments.pix_to_face.shape
    if obstacle_depth.ndim != 4 or obstacle_depth.shape[0] not in (1, b) or obstacle_depth.shape[1:] != (n, h, w):
        raise ValueError(f"obstacle_depth must be (B or 1, {n}, {h}, {w}), got {tuple(obstacle_depth.shape)}")
    keep = fragments.zbuf.detach() < obstacle_depth.to(fragments.zbuf.dtype)[..., None]
    return fragments.masked(keep)
