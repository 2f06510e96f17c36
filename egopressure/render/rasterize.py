"""Tile-binned differentiable mesh rasterizer in pure torch.

Why it is written here: the fitting stages need a differentiable rasterizer
that runs on CPU and on CUDA from the same code, and none of the usual ones
fits. PyTorch3D, Kaolin (DIB-R) and nvdiffrast ship no CPU wheels for this
torch (PyTorch3D's CPU path is also brute force over pixels x faces); they
need a CUDA toolchain at install time. This module is plain torch tensor code:
the device follows the inputs, and the same tests run everywhere.

Algorithm (per frame b and view n, all of them batched together):

1. Setup: project the vertices (`cameras.project`), gather the faces' three
   raster-space vertices, and cull faces that are degenerate (|area| below
   `RasterSettings.degenerate_area`), have a vertex nearer than the near plane
   (`znear`: faces behind or crossing it are culled, not clipped), face away
   when `cull_backfaces` is set, or whose box misses the image. Each surviving
   face becomes four linear functions of the pixel position: its three edge
   distances (pixels, positive inside) and a depth key (smaller = nearer).
2. Coarse pass (no autograd): every face box, grown by the blur radius, is
   binned into the `tile_size` x `tile_size` screen tiles it overlaps, less
   the tiles that no pixel of the face's reach can touch (a linear function
   peaks at a corner of the tile); the (tile, face) pairs are sorted by tile
   into candidate lists. Tiles are grouped by candidate count into chunks of
   at most `max_pairs_per_chunk` (pixel, candidate) pairs, which bounds
   memory and the padding of the candidate lists.
3. Fine pass (no autograd): per chunk, the four functions are evaluated for
   every (pixel, candidate) pair as separable sums (row term + column term,
   one add per pair) and `topk` picks the K slots (`pick_slots`): first the
   faces that cover the pixel centre, nearest in depth first (the z-buffer);
   then, in soft mode, the faces within the blur radius, nearest to the pixel
   in the image first (those that cover it most). The blur test is
   conservative: a pixel beyond every edge line by less than the radius (and
   inside the grown box) passes, so faces slightly beyond it near a sharp
   vertex can take a slot (their coverage is below ~`blur_eps`).
4. Evaluation (autograd): only the selected (pixel, face) pairs are evaluated
   again from the differentiable vertex positions: barycentrics,
   perspective-correct depth, and the signed squared distance to the face
   boundary (`_PairEvaluation`, which evaluates them once more in chunks in
   the backward pass instead of keeping ~40 intermediate tensors per pair).
   Forward and backward cost O(covered pixels x K), not O(pixels x faces).

Host syncs: the coarse pass reads a few sizes (pair count, chunk bounds) back
from the device; nothing else leaves it.

`egopressure.render.brute_force` runs the same selection over all pixels x
faces; it is the reference for the tiles and the speed baseline.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from egopressure.render.cameras import Cameras, OrthographicPadCamera, PinholeCameras
from egopressure.render.fragments import Fragments

_PAD_EDGE = -1e30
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


# -- setup ------------------------------------------------------------------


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


def _cross(ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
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
        area2 = _cross(ex[..., 0], ey[..., 0], -ex[..., 2], -ey[..., 2])  # (I, F), twice the signed area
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
        edges[..., 2] = torch.where(valid[..., None], edges[..., 2], torch.full_like(edges[..., 2], _PAD_EDGE))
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
    pad[0, :3, 2] = _PAD_EDGE
    return pad


# -- selection (no autograd) --------------------------------------------------


@dataclass(frozen=True)
class Selection:
    """The K slots of every pixel, before differentiable evaluation.

    face: (I * H * W, K) long, face index into the mesh's F faces, -1 = empty.
    inside: (I * H * W, K) bool, the pixel centre is inside the face.
    """

    face: Tensor
    inside: Tensor


def _empty_selection(setup: FaceSetup, k: int, device, spare_rows: int = 0) -> Selection:
    h, w = setup.image_size
    p = setup.num_images * h * w + spare_rows
    return Selection(torch.full((p, k), -1, dtype=torch.long, device=device),
                     torch.zeros((p, k), dtype=torch.bool, device=device))


def pick_slots(val: Tensor, offset: Tensor, cand: Tensor, k: int, radius: float) -> tuple[Tensor, Tensor]:
    """Pick the k slots of each pixel among its candidate faces.

    Faces that cover the pixel come first, nearest first (the plane's depth
    key at the pixel: -1 / depth for pinhole views, depth for the pad
    camera). Then, in soft mode (radius > 0), the faces within `radius`
    pixels, nearest to the pixel in the image first (by the distance beyond
    their edge lines, a lower bound of the distance to the face): the faces
    that cover it most. `offset` (beyond any depth key) keeps them behind the
    covering ones.

    val: (4, ..., M) the three edge distances and the plane key of every
    (pixel, candidate) pair (overwritten); offset, cand: (..., M)
    broadcastable per-candidate offsets and ids. Returns face ids (..., k)
    (-1 = empty) and inside flags (..., k).
    """
    min_edge = torch.minimum(val[0], val[1])
    torch.minimum(min_edge, val[2], out=min_edge)
    if radius > 0:
        key = offset - min_edge
        torch.where(min_edge >= 0, val[3], key, out=key)
    else:
        key = val[3].masked_fill_(min_edge < 0, math.inf)
    m = key.shape[-1]
    if k == 1:
        _, ki = key.min(dim=-1, keepdim=True)
    else:
        _, ki = key.topk(min(k, m), dim=-1, largest=False, sorted=True)
    edge = torch.gather(min_edge, -1, ki)
    hit = edge >= -radius  # padding candidates and faces beyond the radius fail
    face = torch.where(hit, torch.gather(cand.expand_as(key), -1, ki), -1)
    inside = edge >= 0
    if ki.shape[-1] < k:
        pad = k - ki.shape[-1]
        face = torch.nn.functional.pad(face, (0, pad), value=-1)
        inside = torch.nn.functional.pad(inside, (0, pad), value=False)
    return face, inside


def select_tiled(setup: FaceSetup, settings: RasterSettings) -> Selection:
    """Coarse tile binning + fine per-tile selection (see the module doc)."""
    h, w = setup.image_size
    k, t, r = settings.faces_per_pixel, settings.tile_size, settings.blur_radius
    device = setup.coef.device
    i_count, f_count = setup.num_images, setup.num_faces
    n_pixels = i_count * h * w
    out = _empty_selection(setup, k, device, spare_rows=1)  # the last row takes pixels beyond the image
    empty = Selection(out.face[:n_pixels], out.inside[:n_pixels])
    n_tx, n_ty = -(-w // t), -(-h // t)
    tiles_per_image = n_tx * n_ty

    # Coarse pass: (tile, face) pairs.
    used = setup.valid.reshape(-1).nonzero().squeeze(1)  # (U,) into I * F
    if used.numel() == 0:
        return empty
    j0, j1, i0, i1 = setup.bbox[used].unbind(-1)
    tj0, ti0 = j0 // t, i0 // t
    wt, ht = j1 // t - tj0 + 1, i1 // t - ti0 + 1
    n_tiles = wt * ht
    total = int(n_tiles.sum())
    rep = torch.repeat_interleave(torch.arange(used.numel(), device=device), n_tiles, output_size=total)
    local = torch.arange(total, device=device) - (torch.cumsum(n_tiles, 0) - n_tiles)[rep]
    wt_r = wt[rep]
    tj, ti = tj0[rep] + local % wt_r, ti0[rep] + local // wt_r
    face_of_pair = used[rep]
    # Drop the pairs where no pixel centre of the tile (within the face box)
    # can pass an edge test: a linear function peaks at a corner of the
    # rectangle. The tolerance keeps rounding from dropping a pair.
    x_lo = torch.maximum(tj * t, j0[rep]).to(setup.coef.dtype) + 0.5
    x_hi = torch.minimum(tj * t + t - 1, j1[rep]).to(setup.coef.dtype) + 0.5
    y_lo = torch.maximum(ti * t, i0[rep]).to(setup.coef.dtype) + 0.5
    y_hi = torch.minimum(ti * t + t - 1, i1[rep]).to(setup.coef.dtype) + 0.5
    ea, eb, ec = setup.coef[face_of_pair, :3].unbind(-1)  # (P, 3) each
    peak = (ea * torch.where(ea > 0, x_hi[:, None], x_lo[:, None])
            + eb * torch.where(eb > 0, y_hi[:, None], y_lo[:, None]) + ec)
    reach = (peak >= -r - 1e-3).all(-1)
    face_of_pair, tj, ti = face_of_pair[reach], tj[reach], ti[reach]
    total = face_of_pair.numel()
    if total == 0:
        return empty
    tile_of_pair = ((face_of_pair // f_count) * n_ty + ti) * n_tx + tj
    tile_sorted, order = torch.sort(tile_of_pair, stable=True)
    face_sorted = face_of_pair[order]
    counts = torch.bincount(tile_sorted, minlength=i_count * tiles_per_image)
    starts = torch.cumsum(counts, 0) - counts
    tiles = counts.nonzero().squeeze(1)
    cnt, o = torch.sort(counts[tiles], descending=True)
    tiles = tiles[o]

    # Fine pass, chunk by chunk of tiles with similar candidate counts.
    arange_t = torch.arange(t, device=device)
    pad_face = setup.coef.shape[0] - 1
    for s, e in _chunks(cnt.tolist(), t * t, settings.max_pairs_per_chunk):
        tl = tiles[s:e]
        m = int(cnt[s])
        ar = torch.arange(m, device=device)
        idx = starts[tl][:, None] + ar
        is_pad = ar[None, :] >= cnt[s:e][:, None]
        cand = torch.where(is_pad, pad_face, face_sorted[idx.clamp(max=total - 1)])  # (C, M)
        cf = setup.coef[cand].permute(2, 3, 0, 1)  # (4, 3, C, M)
        img, trem = tl // tiles_per_image, tl % tiles_per_image
        py = (trem // n_tx)[:, None] * t + arange_t  # (C, T) pixel rows
        px = (trem % n_tx)[:, None] * t + arange_t  # (C, T) pixel columns
        xs, ys = (px + 0.5).to(cf.dtype), (py + 0.5).to(cf.dtype)
        ax = cf[:, 0, :, None, :] * xs[None, :, :, None] + cf[:, 2, :, None, :]  # (4, C, Tx, M)
        by = cf[:, 1, :, None, :] * ys[None, :, :, None]  # (4, C, Ty, M)
        # Pixels outside a candidate's box fail its first edge test.
        box = setup.bbox[cand]  # (C, M, 4)
        ax[0] = _outside_box(ax[0], px[:, :, None], box[:, None, :, 0], box[:, None, :, 1])
        by[0] = _outside_box(by[0], py[:, :, None], box[:, None, :, 2], box[:, None, :, 3])
        val = ax[:, :, None, :, :] + by[:, :, :, None, :]  # (4, C, Ty, Tx, M)
        offset = setup.key_offset[cand][:, None, None, :]
        face, inside = pick_slots(val, offset, (cand % f_count)[:, None, None, :], k, r)  # (C, Ty, Tx, K)
        # Pixels of edge tiles beyond the image go to the spare last row.
        pix = (img[:, None] * h + py)[:, :, None] * w + px[:, None, :]  # (C, Ty, Tx)
        pix = torch.where((py < h)[:, :, None] & (px < w)[:, None, :], pix, n_pixels).reshape(-1)
        out.face[pix] = face.reshape(-1, k)
        out.inside[pix] = inside.reshape(-1, k)
    return empty


def _outside_box(val: Tensor, pix: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """`val` where lo <= pix <= hi (broadcast), a never-covering value elsewhere."""
    return torch.where((pix >= lo) & (pix <= hi), val, torch.full_like(val, _PAD_EDGE))


def _chunks(counts_desc: list[int], pixels_per_tile: int, max_pairs: int, ratio: float = 0.7):
    """Split tiles sorted by descending candidate count into (start, end)
    chunks of at most `max_pairs` (pixel, candidate) pairs whose counts are
    within `ratio` of the chunk's largest (bounds the padding waste)."""
    neg = [-c for c in counts_desc]
    s, n = 0, len(counts_desc)
    while s < n:
        m = counts_desc[s]
        cap = max(1, max_pairs // (pixels_per_tile * m))
        similar = bisect.bisect_right(neg, -math.ceil(m * ratio))
        e = max(s + 1, min(s + cap, similar))
        yield s, e
        s = e


# -- differentiable evaluation -----------------------------------------------


def _face_records(setup: FaceSetup) -> Tensor:
    """Differentiable per-face constants of the pixel evaluation, (7, I * F, 3),
    per edge i (vertex i -> i + 1): start x, y; direction x, y; 1 / length^2;
    1 / (twice the signed area) (the same for the three); and the depth of
    vertex i (pinhole: 1 / depth)."""
    fx, fy = setup.face_xy.unbind(-1)  # (I, F, 3)
    ex, ey = fx.roll(-1, dims=-1) - fx, fy.roll(-1, dims=-1) - fy
    valid = setup.valid[..., None]
    area2 = _cross(ex[..., :1], ey[..., :1], -ex[..., 2:], -ey[..., 2:])  # (I, F, 1)
    inv_area2 = (1.0 / torch.where(valid, area2, torch.ones_like(area2))).expand_as(ex)
    inv_len2 = 1.0 / torch.where(valid, ex * ex + ey * ey, torch.ones_like(ex))
    z = setup.face_z
    if setup.is_perspective:
        z = 1.0 / torch.where(valid, z, torch.ones_like(z))
    # Field-major so that each field of the gathered pairs is contiguous.
    return torch.stack([fx, fy, ex, ey, inv_len2, inv_area2, z]).reshape(7, -1, 3)


def _evaluate_pairs(rec: Tensor, x: Tensor, y: Tensor, inside: Tensor, perspective: bool
                    ) -> tuple[Tensor, Tensor, Tensor]:
    """Depth (Q,), barycentrics (Q, 3) and signed squared distance (Q,) of
    (pixel, face) pairs from the faces' records (7, Q, 3) (`_face_records`)
    and the pixel centres x, y (Q, 1)."""
    vx, vy, ex, ey, inv_len2, inv_area2, zv = rec.unbind(0)  # (Q, 3) each
    dx, dy = x - vx, y - vy  # the pixel relative to each edge's start (well conditioned)
    # Screen-space barycentric of vertex i + 2 from edge i, rolled to vertex order.
    w_screen = ((ex * dy - ey * dx) * inv_area2).roll(2, dims=-1)
    # Squared distance to the boundary: nearest point on each edge segment.
    t = ((dx * ex + dy * ey) * inv_len2).clamp(0.0, 1.0)
    d2 = ((dx - t * ex).square() + (dy - t * ey).square()).amin(dim=-1)
    dists = torch.where(inside, -d2, d2)
    # Outside the face (soft mode) interpolate at the clamped point.
    clipped = w_screen.clamp_min(0.0)
    clipped = clipped / clipped.sum(-1, keepdim=True).clamp_min(1e-12)
    w_screen = torch.where(inside[:, None], w_screen, clipped)
    if perspective:
        u = w_screen * zv  # zv holds 1 / depth
        inv_z = u.sum(-1)
        return 1.0 / inv_z, u / inv_z[:, None], dists
    return (w_screen * zv).sum(-1), w_screen, dists


def _evaluate_pairs_backward(rec: Tensor, x: Tensor, y: Tensor, inside: Tensor, perspective: bool,
                             grad_z: Tensor, grad_bary: Tensor, grad_dists: Tensor) -> Tensor:
    """Gradient (7, Q, 3) w.r.t. the records of `_evaluate_pairs`, by hand
    (it recomputes the forward intermediates; no autograd graph).

    The squared distance to an edge segment is min_t |d - t e|^2, so its
    gradient at the optimal (or clamped) t is that of |d - t e|^2 at fixed t
    (the derivative in t vanishes there): 1 / |e|^2 gets none."""
    vx, vy, ex, ey, inv_len2, inv_area2, zv = rec.unbind(0)
    dx, dy = x - vx, y - vy
    c = ex * dy - ey * dx
    ws = (c * inv_area2).roll(2, dims=-1)
    ins = inside[:, None]
    cw = ws.clamp_min(0.0)
    cw_sum = cw.sum(-1, keepdim=True).clamp_min(1e-12)
    wc = torch.where(ins, ws, cw / cw_sum)
    if perspective:
        u = wc * zv
        inv_u = 1.0 / u.sum(-1, keepdim=True)
        g_u = (grad_bary - (grad_z[:, None] + (grad_bary * u).sum(-1, keepdim=True)) * inv_u) * inv_u
        g_wc, g_zv = g_u * zv, g_u * wc
    else:
        g_wc, g_zv = grad_bary + grad_z[:, None] * zv, grad_z[:, None] * wc
    g_clip = (g_wc - (g_wc * wc).sum(-1, keepdim=True)) / cw_sum * (ws > 0)
    g_ca = torch.where(ins, g_wc, g_clip).roll(-2, dims=-1)  # gradient of c * inv_area2
    g_c, g_area = g_ca * inv_area2, g_ca * c
    # Signed squared distance: only the nearest edge carries it.
    t = ((dx * ex + dy * ey) * inv_len2).clamp(0.0, 1.0)
    qx, qy = dx - t * ex, dy - t * ey
    nearest = (qx.square() + qy.square()).argmin(dim=-1, keepdim=True)
    g_d2 = torch.zeros_like(qx).scatter_(-1, nearest, torch.where(inside, -grad_dists, grad_dists)[:, None])
    g_qx, g_qy = 2 * qx * g_d2, 2 * qy * g_d2
    g_dx = g_qx - g_c * ey
    g_dy = g_qy + g_c * ex
    g_ex = g_c * dy - t * g_qx
    g_ey = -g_c * dx - t * g_qy
    return torch.stack([-g_dx, -g_dy, g_ex, g_ey, torch.zeros_like(g_dx), g_area, g_zv])


class _PairEvaluation(torch.autograd.Function):
    """`_evaluate_pairs` for the selected pairs with a hand-written backward
    (`_evaluate_pairs_backward`), evaluated `chunk` pairs at a time: no
    autograd graph of ~40 tensors per pair is kept."""

    @staticmethod
    def forward(ctx, records, fq, x, y, inside, perspective, chunk):
        ctx.save_for_backward(records, fq, x, y, inside)
        ctx.perspective, ctx.chunk = perspective, chunk
        return _evaluate_pairs(records.index_select(1, fq), x, y, inside, perspective)

    @staticmethod
    def backward(ctx, grad_z, grad_bary, grad_dists):
        records, fq, x, y, inside = ctx.saved_tensors
        grad_records = torch.zeros_like(records)
        for s in range(0, fq.numel(), ctx.chunk):
            sl = slice(s, s + ctx.chunk)
            g = _evaluate_pairs_backward(records.index_select(1, fq[sl]), x[sl], y[sl], inside[sl],
                                         ctx.perspective, grad_z[sl], grad_bary[sl], grad_dists[sl])
            grad_records.index_add_(1, fq[sl], g)
        return grad_records, None, None, None, None, None, None


_RECOMPUTE_CHUNK = 1 << 18
"""Pairs evaluated at once by the backward pass of `_PairEvaluation`."""


def evaluate_fragments(setup: FaceSetup, selection: Selection, blur_sigma: float) -> Fragments:
    """Differentiable barycentrics, depth and signed distance of the selected
    (pixel, face) pairs, scattered into dense `Fragments`."""
    b, n = setup.batch, setup.views
    h, w = setup.image_size
    k = selection.face.shape[-1]
    f_count = setup.num_faces
    flat = selection.face.reshape(-1)
    q = (flat >= 0).nonzero().squeeze(1)  # (Q,) into I * H * W * K
    pixel = q // k
    fq = (pixel // (h * w)) * f_count + flat[q]  # into the I * F setup faces
    dtype = setup.face_xy.dtype
    x = ((pixel % w).to(dtype) + 0.5)[:, None]
    y = (((pixel // w) % h).to(dtype) + 0.5)[:, None]
    inside = selection.inside.reshape(-1)[q]
    records = _face_records(setup)
    if records.requires_grad:
        z, bary, dists = _PairEvaluation.apply(records, fq, x, y, inside, setup.is_perspective, _RECOMPUTE_CHUNK)
    else:
        z, bary, dists = _evaluate_pairs(records.index_select(1, fq), x, y, inside, setup.is_perspective)

    total = b * n * h * w * k
    shape = (b, n, h, w, k)
    return Fragments(
        pix_to_face=selection.face.reshape(shape),
        zbuf=_scatter(total, q, z).reshape(shape),
        bary_coords=_scatter(total, q, bary).reshape(*shape, 3),
        dists=_scatter(total, q, dists).reshape(shape),
        inside=selection.inside.reshape(shape),
        blur_sigma=float(blur_sigma),
        is_perspective=setup.is_perspective,
    )


def _scatter(total: int, index: Tensor, values: Tensor) -> Tensor:
    """Dense (total, *values.shape[1:]) filled with -1, `values` at `index`."""
    base = torch.full((total, *values.shape[1:]), -1.0, dtype=values.dtype, device=values.device)
    return base.index_put_((index,), values)


# -- the module ---------------------------------------------------------------


class MeshRasterizer:
    """Rasterize meshes into `Fragments`, binning faces into screen tiles.

    `MeshRasterizer(settings)(verts, faces, cameras)`:
        verts: (B, V, 3) world metres (float32 or float64, any device);
        faces: (F, 3) long vertex indices, shared by the B frames;
        cameras: `PinholeCameras` with N views (batch (N,) or (B, N)) or the
            `OrthographicPadCamera` (N = 1).
    Returns `Fragments` of shape (B, N, H, W, K).
    """

    def __init__(self, settings: RasterSettings | None = None) -> None:
        self.settings = settings or RasterSettings()

    def select(self, setup: FaceSetup) -> Selection:
        return select_tiled(setup, self.settings)

    def __call__(self, verts: Tensor, faces: Tensor, cameras: Cameras) -> Fragments:
        setup = setup_faces(verts, faces, cameras, self.settings)
        with torch.no_grad():
            selection = self.select(setup)
        return evaluate_fragments(setup, selection, self.settings.blur_sigma)
