"""Cameras for the differentiable renderer: OpenCV pinhole views and the
orthographic virtual camera under the pad.

Both camera kinds turn world points (B, V, 3) metres into *raster*
coordinates (B, N, V, 2) and a depth (B, N, V) metres, for N views.

Raster coordinates are the rasterizer's internal image coordinates: x along
columns, y along rows, in pixels, with pixel (row i, col j) covering
[j, j + 1) x [i, i + 1), so its centre is (j + 0.5, i + 0.5). OpenCV puts the
centre of pixel (0, 0) at (0.0, 0.0); `opencv_to_raster` and
`raster_to_opencv` are the one conversion between the two. Integer raster
coordinates are pixel corners, which is what the tile binning needs.

- `PinholeCameras`: the rig's OpenCV pinhole model without lens distortion
  (the fitting stage undistorts its observations into pinhole crops).
  World -> camera `P_cam = R P_world + T` (metres), x right, y down, z forward;
  depth is the camera-frame z. Batched over views (N,) shared by every frame,
  or per (frame, view) (B, N) for hand-centred crops with a K per crop.
- `OrthographicPadCamera`: looks at the hand from below the pad. Its image is
  exactly the Sensel grid (105 rows x 185 columns): raster (x, y) is the grid
  corner coordinate (col, row) of `egopressure.rig.pad`, so the centre of cell
  (r, c) is `grid_to_pad_xy(c + 0.5, r + 0.5)`. Depth is the distance from the
  pad plane, -z_world: 0 exactly at contact, positive above the pad, negative
  for what sinks into it.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from egopressure.rig.pad import GRID_COLS, GRID_ROWS, PAD_HEIGHT_M, PAD_WIDTH_M

DEFAULT_PINHOLE_ZNEAR_M = 0.01
"""Near plane of the pinhole cameras, metres (camera-frame z)."""

_MIN_DIVISOR = 1e-12


def opencv_to_raster(uv: Tensor) -> Tensor:
    """OpenCV pixel coordinates (..., 2) (u = column, v = row, pixel centres at
    integers) -> raster coordinates (..., 2) (pixel centres at +0.5)."""
    return uv + 0.5


def raster_to_opencv(xy: Tensor) -> Tensor:
    """Raster coordinates (..., 2) -> OpenCV pixel coordinates (..., 2); inverse
    of `opencv_to_raster`."""
    return xy - 0.5


def pixel_centers(image_size: tuple[int, int], *, device=None, dtype=torch.float32) -> Tensor:
    """Raster coordinates of every pixel centre, (H, W, 2) as (x, y)."""
    h, w = image_size
    ys = torch.arange(h, device=device, dtype=dtype) + 0.5
    xs = torch.arange(w, device=device, dtype=dtype) + 0.5
    return torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1)


def _check_image_size(image_size) -> tuple[int, int]:
    try:
        h, w = (int(s) for s in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (H, W), got {image_size!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size must be positive (H, W), got {image_size!r}")
    return h, w


def _check_verts(verts: Tensor) -> None:
    if not isinstance(verts, Tensor) or verts.ndim != 3 or verts.shape[-1] != 3:
        shape = tuple(verts.shape) if isinstance(verts, Tensor) else type(verts).__name__
        raise ValueError(f"verts must be a tensor (B, V, 3) in world metres, got {shape}")


class PinholeCameras:
    """OpenCV pinhole cameras without distortion, batched over views.

    Args:
        K: (N, 3, 3) or (B, N, 3, 3) camera matrices, pixels (OpenCV: pixel
            centres at integer coordinates). A (3, 3) K is taken as N = 1.
        R: world -> camera rotations, same leading dims as K (or broadcastable).
        T: world -> camera translations (..., 3), metres: P_cam = R P_world + T.
        image_size: (H, W) pixels, shared by every view.
        znear: near plane, metres of camera z; faces with a vertex nearer than
            this are not rendered.

    Leading dims (N,) are shared by every frame of a batch; (B, N) give one
    camera per (frame, view), e.g. hand-centred crops. Tensors keep their
    device; the dtype is promoted to the verts' dtype at projection.
    """

    is_perspective = True
    front_face_sign = -1.0
    """Sign of the raster-space signed area of a face seen from its front
    (outward normal towards the camera): OpenCV's y-down image flips it."""

    def __init__(self, K: Tensor, R: Tensor, T: Tensor, image_size: tuple[int, int],
                 znear: float = DEFAULT_PINHOLE_ZNEAR_M) -> None:
        K, R, T = (torch.as_tensor(a) for a in (K, R, T))
        if K.ndim == 2:
            K, R, T = K[None], R[None] if R.ndim == 2 else R, T[None] if T.ndim == 1 else T
        if K.shape[-2:] != (3, 3) or K.ndim not in (3, 4):
            raise ValueError(f"PinholeCameras: K must be (N, 3, 3) or (B, N, 3, 3), got {tuple(K.shape)}")
        if R.shape[-2:] != (3, 3) or R.ndim not in (3, 4):
            raise ValueError(f"PinholeCameras: R must be (N, 3, 3) or (B, N, 3, 3), got {tuple(R.shape)}")
        if T.shape[-1:] != (3,) or T.ndim not in (2, 3):
            raise ValueError(f"PinholeCameras: T must be (N, 3) or (B, N, 3), got {tuple(T.shape)}")
        try:
            batch = torch.broadcast_shapes(K.shape[:-2], R.shape[:-2], T.shape[:-1])
        except RuntimeError:
            raise ValueError(
                f"PinholeCameras: leading dims of K {tuple(K.shape[:-2])}, R {tuple(R.shape[:-2])} and "
                f"T {tuple(T.shape[:-1])} do not match") from None
        dtype = torch.promote_types(torch.promote_types(K.dtype, R.dtype), T.dtype)
        if not dtype.is_floating_point:
            dtype = torch.get_default_dtype()
        self.K = K.to(dtype).expand(*batch, 3, 3)
        self.R = R.to(dtype).expand(*batch, 3, 3)
        self.T = T.to(dtype).expand(*batch, 3)
        self.image_size = _check_image_size(image_size)
        self.znear = float(znear)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """(N,) for views shared by all frames, (B, N) for per-frame cameras."""
        return tuple(self.R.shape[:-2])

    @property
    def num_views(self) -> int:
        return self.batch_shape[-1]

    @property
    def device(self) -> torch.device:
        return self.R.device

    def to(self, device=None, dtype=None) -> "PinholeCameras":
        return PinholeCameras(self.K.to(device, dtype), self.R.to(device, dtype), self.T.to(device, dtype),
                              self.image_size, self.znear)

    def __getitem__(self, views) -> "PinholeCameras":
        """A subset of the views (indexing the last batch dim)."""
        return PinholeCameras(self.K[..., views, :, :], self.R[..., views, :, :], self.T[..., views, :],
                              self.image_size, self.znear)

    def _params(self, batch_size: int, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """K, R, T as (B or 1, N, ...) in `like`'s dtype and device."""
        K, R, T = (a.to(device=like.device, dtype=like.dtype) for a in (self.K, self.R, self.T))
        if K.ndim == 3:
            return K[None], R[None], T[None]
        if K.shape[0] != batch_size:
            raise ValueError(
                f"PinholeCameras: per-frame cameras have batch {K.shape[0]} but verts have batch {batch_size}")
        return K, R, T

    def world_to_camera(self, verts: Tensor) -> Tensor:
        """World points (B, V, 3) metres -> camera frame (B, N, V, 3) metres."""
        _check_verts(verts)
        _, R, T = self._params(verts.shape[0], verts)
        return torch.einsum("bnij,bvj->bnvi", R.expand(verts.shape[0], *R.shape[1:]), verts) + T[:, :, None, :]

    def project(self, verts: Tensor) -> tuple[Tensor, Tensor]:
        """World points (B, V, 3) -> raster coordinates (B, N, V, 2) and depth
        (camera z) (B, N, V) metres. Points at z <= 0 get finite placeholder
        coordinates (the rasterizer culls them by depth)."""
        p = self.world_to_camera(verts)
        K, _, _ = self._params(verts.shape[0], verts)
        z = p[..., 2]
        safe_z = torch.where(z > _MIN_DIVISOR, z, torch.ones_like(z))
        xn, yn = p[..., 0] / safe_z, p[..., 1] / safe_z
        K = K[:, :, None]  # (B|1, N, 1, 3, 3)
        u = K[..., 0, 0] * xn + K[..., 0, 1] * yn + K[..., 0, 2]
        v = K[..., 1, 1] * yn + K[..., 1, 2]
        return opencv_to_raster(torch.stack([u, v], dim=-1)), z

    def project_opencv(self, verts: Tensor) -> Tensor:
        """World points (B, V, 3) -> OpenCV pixel coordinates (B, N, V, 2)."""
        xy, _ = self.project(verts)
        return raster_to_opencv(xy)

    def pixel_rays(self) -> tuple[Tensor, Tensor]:
        """Ray origins (..., 3) and unit directions (..., H, W, 3) in the world
        through every pixel centre, leading dims `batch_shape` (for ray-casting
        references and debugging)."""
        h, w = self.image_size
        uv = raster_to_opencv(pixel_centers((h, w), device=self.device, dtype=self.R.dtype))
        pix = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)  # (H, W, 3)
        Kinv = torch.linalg.inv(self.K)
        d_cam = torch.einsum("...ij,hwj->...hwi", Kinv, pix)
        d_world = torch.einsum("...ji,...hwj->...hwi", self.R, d_cam)
        origin = -torch.einsum("...ji,...j->...i", self.R, self.T)
        return origin, d_world / d_world.norm(dim=-1, keepdim=True)


class OrthographicPadCamera:
    """The virtual orthographic camera under the pad, looking up at the hand.

    Image (H, W) = (105, 185): the Sensel grid, row-major, raster (x, y) =
    grid corner coordinate (col, row) of `egopressure.rig.pad`. Depth is
    -z_world (metres above the pad plane). One view (N = 1) shared by all
    frames. `znear` defaults to -inf: what sinks below the pad is rendered too,
    with negative depth, so a contact loss can push it out.

    Seen from below, world x runs along columns and world y along rows, which
    is a mirror image; `front_face_sign` accounts for it in back-face culling.
    """

    is_perspective = False
    front_face_sign = 1.0
    image_size = (GRID_ROWS, GRID_COLS)
    batch_shape = (1,)
    num_views = 1

    def __init__(self, znear: float = -math.inf) -> None:
        self.znear = float(znear)

    def to(self, device=None, dtype=None) -> "OrthographicPadCamera":
        return self

    def project(self, verts: Tensor) -> tuple[Tensor, Tensor]:
        """World points (B, V, 3) -> raster coordinates (B, 1, V, 2) = grid
        (col, row), and depth -z (B, 1, V) metres."""
        _check_verts(verts)
        x = (verts[..., 0] + PAD_WIDTH_M / 2) * (GRID_COLS / PAD_WIDTH_M)
        y = (verts[..., 1] + PAD_HEIGHT_M / 2) * (GRID_ROWS / PAD_HEIGHT_M)
        return torch.stack([x, y], dim=-1)[:, None], -verts[..., 2][:, None]

    def project_opencv(self, verts: Tensor) -> Tensor:
        """World points (B, V, 3) -> pixel coordinates (B, 1, V, 2), OpenCV
        convention (centre of cell (r, c) at (c, r))."""
        xy, _ = self.project(verts)
        return raster_to_opencv(xy)


Cameras = PinholeCameras | OrthographicPadCamera
"""Any camera the rasterizer accepts."""
