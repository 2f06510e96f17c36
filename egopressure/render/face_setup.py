"""The rasterizer's settings and its first step, the face setup (the whole
algorithm: `egopressure.render.rasterize`).

Setup: project the vertices (`cameras.project`), gather the faces' three
raster-space vertices, and cull faces that are degenerate (|area| below
`RasterSettings.degenerate_area`), have a vertex nearer than the near plane
(`znear`: faces behind or crossing it are culled, not clipped), face away
when `cull_backfaces` is set, or whose box misses the image. Each surviving
face becomes four linear functions of the pixel position: its three edge
distances (pixels, positive inside) and a depth key (smaller = nearer).

The setup is shared by the tiled, brute-force and face-box selections
(`egopressure.render.face_selection`, `.brute_force`, `.facebox`) and by the
differentiable evaluation (`egopressure.render.rasterize`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from egopressure.render.cameras import Cameras, OrthographicPadCamera, PinholeCameras

PAD_EDGE = -1e30
"""Edge-function offset of padding candidates: never covers a pixel."""
_TIE_BREAK_PX = 1e-3
"""Largest bias (pixels) by which ties in the distance of blurred faces are
broken by face index."""


@dataclass(frozen=True)
class RasterSettings:
    """How to rasterize."""

    faces_per_pixel: int = 1
    """K, the number of faces kept per pixel: the covering ones nearest first,
    then (soft mode) the blurred ones nearest to the pixel first; 1 for a
    hard z-buffer."""
    blur_sigma: float = 0.0
    """Width of the soft edge, pixels^2: coverage is sigmoid(-dists / sigma).
    0 rasterizes hard (only faces that cover the pixel centre)."""
    blur_eps: float = 1e-4
    """Faces whose coverage at a pixel would be below this are not kept:
    the blur radius is sqrt(sigma * log(1 / eps - 1)) pixels."""
    tile_size: int = 8
    """Side of the square screen tiles of the coarse pass, pixels."""
    cull_backfaces: bool = False
    """Drop faces whose outward normal (counter-clockwise vertex order seen
    from outside) points away from the camera."""
    znear: float | None = None
    """Near plane, metres of depth; None takes the camera's (pinhole: 0.01 m,
    pad camera: -inf). Faces with a vertex nearer than it are culled."""
    max_pairs_per_chunk: int = 1 << 20
    """Memory bound of the fine pass: (pixel, candidate) pairs evaluated at
    once (about 30 bytes each)."""
    degenerate_area: float = 1e-8
    """Faces with |twice the raster-space signed area| below this (pixels^2)
    are culled as degenerate."""
    check_inputs: bool = True
    """Validate shapes and face indices (costs a device sync; switch off in
    tight loops once the inputs are known good)."""

    def __post_init__(self) -> None:
        if self.faces_per_pixel < 1:
            raise ValueError(f"RasterSettings.faces_per_pixel must be >= 1, got {self.faces_per_pixel}")
        if self.blur_sigma < 0:
            raise ValueError(f"RasterSettings.blur_sigma must be >= 0, got {self.blur_sigma}")
        if not 0 < self.blur_eps < 0.5:
            raise ValueError(f"RasterSettings.blur_eps must be in (0, 0.5), got {self.blur_eps}")
        if self.tile_size < 1:
            raise ValueError(f"RasterSettings.tile_size must be >= 1, got {self.tile_size}")
        if self.max_pairs_per_chunk < 1:
            raise ValueError("RasterSettings.max_pairs_per_chunk must be >= 1")

    @property
    def blur_radius(self) -> float:
        """Distance (pixels) beyond a face's edge within which it is kept."""
        if self.blur_sigma == 0:
            return 0.0
        return math.sqrt(self.blur_sigma * math.log(1.0 / self.blur_eps - 1.0))


@dataclass(frozen=True)
class FaceSetup:
    """Projected faces of I = B * N images, shared by the tiled and the
    brute-force selection.

    face_xy: (I, F, 3, 2) raster coordinates of each face's vertices (autograd).
    face_z: (I, F, 3) their depth, metres (autograd).
    valid: (I, F) bool, the face survived culling.
    coef: (I * F + 1, 4, 3) detached (a, b, c) of the functions a x + b y + c:
        three edge distances (pixels, positive inside) and the depth key; the
        last row is a padding face that covers nothing. The plane key is
        exact inside the face (hard mode).
    key_offset: (I * F + 1,) detached, per face: larger than any depth key
        (see `selection_key`), plus a tie-breaking bias below 1e-3 pixels.
    bbox: (I * F + 1, 4) long, first/last pixel column, first/last pixel
        row of the face box grown by the blur radius, clamped to the image
        (pixels outside it are never selected, which bounds the conservative
        blur test near sharp vertices).
    """

    batch: int
    views: int
    image_size: tuple[int, int]
    face_xy: Tensor
    face_z: Tensor
    valid: Tensor
    coef: Tensor
    key_offset: Tensor
    bbox: Tensor
    is_perspective: bool

    @property
    def num_images(self) -> int:
        return self.batch * self.views

    @property
    def num_faces(self) -> int:
        return self.face_xy.shape[1]


def _check_mesh(verts: Tensor, faces: Tensor, check: bool) -> Tensor:
    if not isinstance(verts, Tensor) or verts.ndim != 3 or verts.shape[-1] != 3:
        shape = tuple(verts.shape) if isinstance(verts, Tensor) else type(verts).__name__
        raise ValueError(f"rasterizer: verts must be (B, V, 3) world metres, got {shape}")
    if not verts.dtype.is_floating_point:
        raise ValueError(f"rasterizer: verts must be floating point, got {verts.dtype}")
    faces = torch.as_tensor(faces, device=verts.device)
    if faces.ndim != 2 or faces.shape[-1] != 3:
        raise ValueError(f"rasterizer: faces must be (F, 3) vertex indices, got {tuple(faces.shape)}")
    if faces.dtype.is_floating_point or faces.dtype == torch.bool:
        raise ValueError(f"rasterizer: faces must be integer vertex indices, got {faces.dtype}")
    faces = faces.long()
    if check and faces.numel() > 0:
        lo, hi = int(faces.min()), int(faces.max())
        if lo < 0 or hi >= verts.shape[1]:
            raise ValueError(f"rasterizer: faces index vertices {lo}..{hi} but verts has {verts.shape[1]}")
    return faces


def cross_xy(ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
    """z component of the cross product of 2D vectors given by their x and y components."""
    return ax * by - ay * bx


def setup_faces(verts: Tensor, faces: Tensor, cameras: Cameras, settings: RasterSettings) -> FaceSetup:
    """Project and cull the faces, and build their edge and depth functions.

    verts (B, V, 3) world metres, faces (F, 3) long; see `FaceSetup`."""
    if not isinstance(cameras, (PinholeCameras, OrthographicPadCamera)):
        raise ValueError(f"rasterizer: cameras must be PinholeCameras or OrthographicPadCamera, got {type(cameras)}")
    faces = _check_mesh(verts, faces, settings.check_inputs)
    h, w = cameras.image_size
    xy, z = cameras.project(verts)  # (B, N, V, 2), (B, N, V)
    b, n = xy.shape[:2]
    i_count, f_count = b * n, faces.shape[0]
    xy = xy.reshape(i_count, verts.shape[1], 2)
    z = z.reshape(i_count, verts.shape[1])
    face_xy = xy[:, faces]  # (I, F, 3, 2)
    face_z = z[:, faces]  # (I, F, 3)
    znear = cameras.znear if settings.znear is None else settings.znear
    if cameras.is_perspective:
        znear = max(znear, 1e-9)  # nothing at or behind the centre of projection
    r = settings.blur_radius

    with torch.no_grad():
        fx, fy, fz = face_xy[..., 0].detach(), face_xy[..., 1].detach(), face_z.detach()
        # Edge i runs from vertex i to vertex i + 1; its opposite vertex is i + 2.
        x0, y0 = fx, fy
        x1, y1 = fx.roll(-1, dims=-1), fy.roll(-1, dims=-1)
        ex, ey = x1 - x0, y1 - y0
        area2 = cross_xy(ex[..., 0], ey[..., 0], -ex[..., 2], -ey[..., 2])  # (I, F), twice the signed area
        finite = torch.isfinite(fx).all(-1) & torch.isfinite(fy).all(-1) & torch.isfinite(fz).all(-1)
        valid = finite & (area2.abs() > settings.degenerate_area) & (fz.amin(-1) >= znear)
        if settings.cull_backfaces:
            valid &= area2 * cameras.front_face_sign > 0
        sign = torch.where(area2 < 0, -1.0, 1.0).to(fx.dtype)
        safe_area2 = torch.where(valid, area2, torch.ones_like(area2))
        # cross(e, p - v) = a x + b y + c
        a_raw, b_raw, c_raw = -ey, ex, ey * x0 - ex * y0  # (I, F, 3)
        inv_len = torch.where(valid[..., None], sign[..., None] / torch.hypot(ex, ey).clamp_min(1e-30),
                              torch.zeros_like(ex))
        edges = torch.stack([a_raw * inv_len, b_raw * inv_len, c_raw * inv_len], dim=-1)  # (I, F, 3, 3)
        edges[..., 2] = torch.where(valid[..., None], edges[..., 2], torch.full_like(edges[..., 2], PAD_EDGE))
        # Barycentric weight of vertex (i + 2) is cross(e_i, p - v_i) / area2.
        raw = torch.stack([a_raw, b_raw, c_raw], dim=-1) / safe_area2[..., None, None]  # (I, F, 3, 3)
        z_opp = fz.roll(-2, dims=-1)  # depth of vertex i + 2, per edge i
        if cameras.is_perspective:
            safe_z = torch.where(valid[..., None], z_opp, torch.ones_like(z_opp))
            key = -(raw / safe_z[..., None]).sum(dim=-2)  # -1/z, smaller = nearer
        else:
            key = (raw * z_opp[..., None]).sum(dim=-2)
        key = torch.where(valid[..., None], key, torch.zeros_like(key))
        coef = torch.cat([edges, key[..., None, :]], dim=-2).reshape(i_count * f_count, 4, 3)
        coef = torch.cat([coef, _padding_coef(coef)], dim=0)
        # Depth keys lie in (-max |key|, max |key|): the offset is beyond all of them.
        key_scale = (1.0 / safe_z if cameras.is_perspective else z_opp).abs()
        base = 1.0 + 2.0 * torch.where(valid[..., None], key_scale, 0.0).amax() if valid.numel() else fx.new_ones(())
        # Faces that share the edge or vertex nearest to a pixel tie in distance:
        # a sub-pixel bias by face index orders them the same way on every path.
        tie = (torch.arange(f_count, device=fx.device, dtype=fx.dtype) / max(f_count, 1)) * _TIE_BREAK_PX
        key_offset = torch.cat([(base + tie).expand(i_count, f_count).reshape(-1), base.reshape(1)])

        # Pixel boxes: pixel j has its centre at j + 0.5.
        big = float(max(h, w) + 2)
        xmin = (fx.amin(-1) - r - 0.5).clamp(-1, big).ceil()
        xmax = (fx.amax(-1) + r - 0.5).clamp(-1, big).floor()
        ymin = (fy.amin(-1) - r - 0.5).clamp(-1, big).ceil()
        ymax = (fy.amax(-1) + r - 0.5).clamp(-1, big).floor()
        j0, j1 = xmin.clamp(min=0).long(), xmax.clamp(max=w - 1).long()
        i0, i1 = ymin.clamp(min=0).long(), ymax.clamp(max=h - 1).long()
        valid &= (j0 <= j1) & (i0 <= i1)
        bbox = torch.stack([j0, j1, i0, i1], dim=-1).reshape(i_count * f_count, 4)
        bbox = torch.cat([bbox, bbox.new_tensor([[1, 0, 1, 0]])])  # the padding face's box is empty

    return FaceSetup(b, n, (h, w), face_xy, face_z, valid, coef, key_offset, bbox, cameras.is_perspective)


def _padding_coef(like: Tensor) -> Tensor:
    pad = torch.zeros((1, 4, 3), dtype=like.dtype, device=like.device)
    pad[0, :3, 2] = PAD_EDGE
    return pad
