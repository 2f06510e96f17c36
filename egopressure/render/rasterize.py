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
   at most `max_pairs_per_chunk` (and `_FINE_CHUNK_PAIRS`) (pixel,
   candidate) pairs, which bounds memory and the padding of the candidate
   lists.
3. Fine pass (no autograd): per chunk, the four functions are evaluated for
   every (pixel, candidate) pair as separable sums (row term + column term,
   one add per pair), candidate-major, and K rounds of plane-wise minima pick
   the K slots (`pick_slots`; far cheaper than `topk` along short rows, and
   equal keys keep the candidates' face order): first the
   faces that cover the pixel centre, nearest in depth first (the z-buffer);
   then, in soft mode, the faces within the blur radius, nearest to the pixel
   in the image first (those that cover it most). The blur test is
   conservative: a pixel beyond every edge line by less than the radius (and
   inside the grown box) passes, so faces slightly beyond it near a sharp
   vertex can take a slot (their coverage is below ~`blur_eps`).
4. Evaluation (autograd): only the selected (pixel, face) pairs are evaluated
   again from the differentiable vertex positions: barycentrics,
   perspective-correct depth, and the signed squared distance to the face
   boundary (`_PairEvaluation`: cache-sized chunks of pairs, field-major
   face records gathered per chunk and written straight into the dense
   fields; its hand-written backward keeps only each pair's nearest edge,
   recomputes the barycentric terms chunk by chunk, and skips the outputs
   that get no gradient, e.g. the barycentrics under silhouette and depth
   shading). Forward and backward cost O(covered pixels x K), not
   O(pixels x faces).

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
    (pixel, candidate) pair; offset, cand: (..., M)
    broadcastable per-candidate offsets and ids. Returns face ids (..., k)
    (-1 = empty) and inside flags (..., k). Of equal keys the earlier
    candidate comes first (the candidates are in face order on every path).
    """
    shape = val.shape[1:]
    return _pick_slots_leading(val.movedim(-1, 1).contiguous(), offset.expand(shape).movedim(-1, 0),
                               cand.expand(shape).movedim(-1, 0), k, radius)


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

    # Fine pass, chunk by chunk of tiles with similar candidate counts. The
    # candidate axis leads, so that the per-pixel selection reduces across
    # whole (pixel-vectorised) planes.
    arange_t = torch.arange(t, device=device)
    pad_face = setup.coef.shape[0] - 1
    max_pairs = min(settings.max_pairs_per_chunk, _FINE_CHUNK_PAIRS)
    for s, e in _chunks(cnt.tolist(), t * t, max_pairs):
        tl = tiles[s:e]
        m = int(cnt[s])
        ar = torch.arange(m, device=device)[:, None]
        idx = starts[tl][None, :] + ar
        is_pad = ar >= cnt[s:e][None, :]
        cand = torch.where(is_pad, pad_face, face_sorted[idx.clamp(max=total - 1)])  # (M, C)
        cf = setup.coef[cand].permute(2, 3, 0, 1)  # (4, 3, M, C)
        img, trem = tl // tiles_per_image, tl % tiles_per_image
        py = (trem // n_tx)[:, None] * t + arange_t  # (C, T) pixel rows
        px = (trem % n_tx)[:, None] * t + arange_t  # (C, T) pixel columns
        xs, ys = (px + 0.5).to(cf.dtype), (py + 0.5).to(cf.dtype)
        ax = cf[:, 0, :, :, None] * xs + cf[:, 2, :, :, None]  # (4, M, C, Tx)
        by = cf[:, 1, :, :, None] * ys  # (4, M, C, Ty)
        # Pixels outside a candidate's box fail its first edge test.
        box = setup.bbox[cand]  # (M, C, 4)
        ax[0] = _outside_box(ax[0], px, box[..., 0, None], box[..., 1, None])
        by[0] = _outside_box(by[0], py, box[..., 2, None], box[..., 3, None])
        val = ax[:, :, :, None, :] + by[:, :, :, :, None]  # (4, M, C, Ty, Tx)
        offset = setup.key_offset[cand][:, :, None, None]
        face, inside = _pick_slots_leading(val, offset, (cand % f_count)[:, :, None, None], k, r)  # (C, Ty, Tx, K)
        # Pixels of edge tiles beyond the image go to the spare last row.
        pix = (img[:, None] * h + py)[:, :, None] * w + px[:, None, :]  # (C, Ty, Tx)
        pix = torch.where((py < h)[:, :, None] & (px < w)[:, None, :], pix, n_pixels).reshape(-1)
        out.face[pix] = face.reshape(-1, k)
        out.inside[pix] = inside.reshape(-1, k)
    return empty


def _pick_slots_leading(val: Tensor, offset: Tensor, cand: Tensor, k: int, radius: float) -> tuple[Tensor, Tensor]:
    """`pick_slots` with the candidate axis first: val (4, M, ...), offset
    and cand broadcastable to (M, ...); returns (..., k) face ids and inside
    flags. The k nearest keys are taken one at a time by plane-wise minima
    (of equal keys the earlier candidate)."""
    m = val.shape[1]
    min_edge = torch.minimum(val[0], val[1])
    torch.minimum(min_edge, val[2], out=min_edge)
    if radius > 0:
        key = offset - min_edge
        torch.where(min_edge >= 0, val[3], key, out=key)
    else:
        key = val[3].masked_fill_(min_edge < 0, math.inf)
    cand = cand.expand(key.shape)
    order = torch.arange(m, dtype=key.dtype, device=key.device).reshape(m, *[1] * (key.ndim - 1))
    big = float(2 * m + 2)
    buf = torch.empty_like(key)
    faces, insides = [], []
    for slot in range(min(k, m)):
        best = key.amin(0, keepdim=True)
        # Index of the first candidate with the best key: the others get + big.
        torch.ne(key, best, out=buf)
        i = torch.add(order, buf, alpha=big, out=buf).amin(0, keepdim=True).clamp_(max=m - 1).long()  # (1, ...)
        edge = min_edge.gather(0, i)
        hit = edge >= -radius  # padding candidates and faces beyond the radius fail
        faces.append(torch.where(hit, cand.gather(0, i), -1))
        insides.append(edge >= 0)
        if slot + 1 < min(k, m):
            key.scatter_(0, i, math.inf)
            min_edge.scatter_(0, i, -math.inf)  # a taken candidate never passes again
    face = torch.cat(faces, 0).movedim(0, -1)
    inside = torch.cat(insides, 0).movedim(0, -1)
    if face.shape[-1] < k:
        pad = k - face.shape[-1]
        face = torch.nn.functional.pad(face, (0, pad), value=-1)
        inside = torch.nn.functional.pad(inside, (0, pad), value=False)
    return face, inside


_FINE_CHUNK_PAIRS = 1 << 18
"""Upper bound of the (pixel, candidate) pairs of one fine-pass chunk (below
`RasterSettings.max_pairs_per_chunk`): their planes stay in cache."""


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

_REC_ROWS = 16
"""Differentiable rows of `_face_records`: start x (3), start y (3),
direction x (3), direction y (3), 1 / area2 (1), vertex depth term (3)."""


def _face_records(setup: FaceSetup) -> tuple[Tensor, Tensor]:
    """Per-face constants of the pixel evaluation, field-major: (16, I * F)
    differentiable and (3, I * F) detached.

    Edge slot j runs from vertex j + 1 to vertex j + 2 (its cross product with
    the pixel gives the screen barycentric of vertex j, so no slot is rolled
    per pair). Differentiable rows: 0-2 start x, 3-5 start y, 6-8 direction
    x, 9-11 direction y, 12 1 / (twice the signed area), 13-15 the depth of
    vertex j (pinhole: 1 / depth). Detached rows: 1 / length^2 per slot (the
    squared distance to a segment is min_t |d - t e|^2, so its gradient at
    the optimal t is that at fixed t: 1 / |e|^2 gets none)."""
    fx, fy = setup.face_xy.unbind(-1)  # (I, F, 3)
    ex0, ey0 = fx.roll(-1, dims=-1) - fx, fy.roll(-1, dims=-1) - fy  # edge i: vertex i -> i + 1
    valid = setup.valid[..., None]
    area2 = _cross(ex0[..., :1], ey0[..., :1], -ex0[..., 2:], -ey0[..., 2:])  # (I, F, 1)
    inv_area2 = 1.0 / torch.where(valid, area2, torch.ones_like(area2))
    sx, sy = fx.roll(-1, dims=-1), fy.roll(-1, dims=-1)
    ex, ey = ex0.roll(-1, dims=-1), ey0.roll(-1, dims=-1)
    z = setup.face_z
    if setup.is_perspective:
        z = 1.0 / torch.where(valid, z, torch.ones_like(z))
    n = fx.shape[0] * fx.shape[1]
    rec = torch.cat([sx, sy, ex, ey, inv_area2, z], dim=-1).reshape(n, _REC_ROWS).t().contiguous()
    with torch.no_grad():
        inv_len2 = 1.0 / torch.where(valid, ex * ex + ey * ey, torch.ones_like(ex))
        inv_len2 = inv_len2.reshape(n, 3).t().contiguous()
    return rec, inv_len2


def _pair_geometry(rec: Tensor, x: Tensor, y: Tensor):
    """dx, dy (pixel relative to each edge slot's start), the edge directions
    and the cross products c (all (3, C)) of gathered records (>= 12, C)."""
    sx, sy, ex, ey = rec[0:3], rec[3:6], rec[6:9], rec[9:12]
    dx, dy = x - sx, y - sy  # well conditioned: relative to the face's own vertices
    return dx, dy, ex, ey, ex * dy - ey * dx


def _evaluate_chunk(rec: Tensor, inv_len2: Tensor, x: Tensor, y: Tensor, inside: Tensor, perspective: bool):
    """Depth (C,), barycentrics (3, C), signed squared distance (C,) of
    (pixel, face) pairs from their gathered records (16, C) and inverse edge
    lengths (3, C) (`_face_records`) and pixel centres x, y (C,); also the
    nearest edge slot (C,) and, there, the segment parameter and the offset
    from the nearest boundary point to the pixel (C,) each (for backward)."""
    dx, dy, ex, ey, c = _pair_geometry(rec, x, y)
    inv_area2, zv = rec[12], rec[13:16]
    w_screen = c * inv_area2
    # Squared distance to the boundary: nearest point on each edge segment.
    t = ((dx * ex + dy * ey) * inv_len2).clamp_(0.0, 1.0)
    qx, qy = dx - t * ex, dy - t * ey
    d2 = qx * qx + qy * qy
    d2_01 = torch.minimum(d2[0], d2[1])
    nearest = (d2[1] < d2[0]).long().masked_fill_(d2[2] < d2_01, 2)  # the first of equal ones, as argmin
    d2 = torch.minimum(d2_01, d2[2])
    dists = torch.where(inside, -d2, d2)
    near = nearest[None]
    t_n, qx_n, qy_n = t.gather(0, near)[0], qx.gather(0, near)[0], qy.gather(0, near)[0]
    # Outside the face (soft mode) interpolate at the clamped point.
    clipped = w_screen.clamp_min(0.0)
    clipped = clipped / clipped.sum(0).clamp_min(1e-12)
    w_screen = torch.where(inside, w_screen, clipped)
    if perspective:
        u = w_screen * zv  # zv holds 1 / depth
        inv_z = u.sum(0)
        z, bary = 1.0 / inv_z, u / inv_z
    else:
        z, bary = (w_screen * zv).sum(0), w_screen
    return z, bary, dists, (nearest, t_n, qx_n, qy_n)


def _backward_chunk(rec: Tensor, x: Tensor, y: Tensor, inside: Tensor, perspective: bool,
                    grad_z: Tensor | None, grad_bary: Tensor | None) -> Tensor:
    """Gradient (16, C) w.r.t. the gathered records (16, C) of the depth and
    barycentrics of `_evaluate_chunk`, by hand (it recomputes the forward
    intermediates; no autograd graph). grad_z (C,), grad_bary (3, C) or None
    (zero)."""
    dx, dy, ex, ey, c = _pair_geometry(rec, x, y)
    inv_area2, zv = rec[12], rec[13:16]
    ws = c * inv_area2
    cw = ws.clamp_min(0.0)
    cw_sum = cw.sum(0).clamp_min(1e-12)
    wc = torch.where(inside, ws, cw / cw_sum)
    if perspective:
        u = wc * zv
        inv_u = 1.0 / u.sum(0)
        if grad_bary is None:
            g_u = (-grad_z * inv_u * inv_u).expand_as(u)
        else:
            gz = 0.0 if grad_z is None else grad_z
            g_u = (grad_bary - (gz + (grad_bary * u).sum(0)) * inv_u) * inv_u
        g_wc, g_zv = g_u * zv, g_u * wc
    else:
        if grad_z is None:
            g_wc, g_zv = grad_bary, torch.zeros_like(wc)
        else:
            g_wc, g_zv = grad_z * zv, grad_z * wc
            if grad_bary is not None:
                g_wc = g_wc + grad_bary
    g_clip = (g_wc - (g_wc * wc).sum(0)) / cw_sum * (ws > 0)
    g_ws = torch.where(inside, g_wc, g_clip)  # gradient of c * inv_area2
    g_c = g_ws * inv_area2
    g_area = (g_ws * c).sum(0, keepdim=True)
    # c = ex dy - ey dx with dx = x - sx, dy = y - sy.
    return torch.cat([g_c * ey, -g_c * ex, g_c * dy, -g_c * dx, g_area, g_zv])


def _add_distance_grad(g: Tensor, nearest: Tensor, t: Tensor, qx: Tensor, qy: Tensor, inside: Tensor,
                       grad_dists: Tensor) -> None:
    """Add the gradient of the signed squared distance (only the nearest
    edge slot carries it) to rows 0-11 of `g` (>= 12, C), in place."""
    g_d2 = 2.0 * torch.where(inside, -grad_dists, grad_dists)
    g_qx, g_qy = qx * g_d2, qy * g_d2  # q = d - t e, d = pixel - start
    near = nearest[None]
    g[0:3].scatter_add_(0, near, -g_qx[None])
    g[3:6].scatter_add_(0, near, -g_qy[None])
    g[6:9].scatter_add_(0, near, (-t * g_qx)[None])
    g[9:12].scatter_add_(0, near, (-t * g_qy)[None])


class _PairEvaluation(torch.autograd.Function):
    """Evaluate the selected (pixel, face) pairs `chunk` at a time, straight
    into the dense (I * H * W * K) zbuf, barycentrics and dists (-1 at empty
    slots), with a hand-written backward: it keeps no autograd graph of ~40
    tensors per pair, only the nearest edge of each pair, and skips the
    outputs that get no gradient."""

    @staticmethod
    def forward(ctx, records, inv_len2, q, fq, x, y, inside, geometry):
        ctx.set_materialize_grads(False)
        zbuf, bary, dists, saved = _evaluate_dense(records, inv_len2, q, fq, x, y, inside, geometry, keep=True)
        ctx.save_for_backward(records, q, fq, x, y, inside, *saved)
        ctx.geometry = geometry
        return zbuf, bary, dists

    @staticmethod
    def backward(ctx, grad_zbuf, grad_bary, grad_dists):
        records, q, fq, x, y, inside, nearest, t_n, qx_n, qy_n = ctx.saved_tensors
        total, perspective, chunk = ctx.geometry
        grad_records = torch.zeros_like(records)
        depth_part = grad_zbuf is not None or grad_bary is not None
        if not depth_part and grad_dists is None:
            return (grad_records,) + (None,) * 7
        for s in range(0, q.numel(), chunk):
            sl = slice(s, s + chunk)
            qc, fc, ins = q[sl], fq[sl], inside[sl]
            if depth_part:
                gz = None if grad_zbuf is None else grad_zbuf.index_select(0, qc)
                gb = None if grad_bary is None else grad_bary.index_select(0, qc).t().contiguous()
                g = _backward_chunk(records.index_select(1, fc), x[sl], y[sl], ins, perspective, gz, gb)
            else:
                g = records.new_zeros((12, qc.numel()))
            if grad_dists is not None:
                _add_distance_grad(g, nearest[sl].long(), t_n[sl], qx_n[sl], qy_n[sl], ins,
                                   grad_dists.index_select(0, qc))
            grad_records[: g.shape[0]].index_add_(1, fc, g)
        return (grad_records,) + (None,) * 7


def _evaluate_dense(records: Tensor, inv_len2: Tensor, q: Tensor, fq: Tensor, x: Tensor, y: Tensor,
                    inside: Tensor, geometry, keep: bool = False):
    """Dense zbuf (total,), barycentrics (total, 3) and dists (total,) of the
    pairs (slots q, setup faces fq, pixel centres x, y), -1 elsewhere; with
    `keep` also the per-pair nearest-edge data for the backward pass."""
    total, perspective, chunk = geometry
    records = records.detach()
    zbuf = records.new_full((total,), -1.0)
    bary = records.new_full((total, 3), -1.0)
    dists = records.new_full((total,), -1.0)
    n = q.numel()
    if keep:
        saved = (torch.empty(n, dtype=torch.uint8, device=q.device), records.new_empty(n),
                 records.new_empty(n), records.new_empty(n))
    for s in range(0, n, chunk):
        sl = slice(s, s + chunk)
        qc, fc = q[sl], fq[sl]
        z, b, d, near = _evaluate_chunk(records.index_select(1, fc), inv_len2.index_select(1, fc), x[sl], y[sl],
                                        inside[sl], perspective)
        zbuf.index_copy_(0, qc, z)
        bary.index_copy_(0, qc, b.t())
        dists.index_copy_(0, qc, d)
        if keep:
            for out, val in zip(saved, near):
                out[sl] = val
    return (zbuf, bary, dists, saved) if keep else (zbuf, bary, dists)


_EVAL_CHUNK = 1 << 17
"""Pairs evaluated at once (forward and backward): small enough for the
intermediates to stay in cache."""


def evaluate_fragments(setup: FaceSetup, selection: Selection, blur_sigma: float) -> Fragments:
    """Differentiable barycentrics, depth and signed distance of the selected
    (pixel, face) pairs, scattered into dense `Fragments`."""
    b, n = setup.batch, setup.views
    h, w = setup.image_size
    k = selection.face.shape[-1]
    flat = selection.face.reshape(-1)
    # (image, row, column, slot) of the filled slots, in slot order.
    img, row, col, slot = (selection.face.reshape(b * n, h, w, k) >= 0).nonzero().unbind(1)
    q = ((img * h + row) * w + col) * k + slot  # (Q,) into I * H * W * K
    fq = img * setup.num_faces + flat.index_select(0, q)  # into the I * F setup faces
    dtype = setup.face_xy.dtype
    x, y = col.to(dtype) + 0.5, row.to(dtype) + 0.5
    inside = selection.inside.reshape(-1).index_select(0, q)
    records, inv_len2 = _face_records(setup)
    geometry = (b * n * h * w * k, setup.is_perspective, _EVAL_CHUNK)
    if records.requires_grad and torch.is_grad_enabled():
        zbuf, bary, dists = _PairEvaluation.apply(records, inv_len2, q, fq, x, y, inside, geometry)
    else:
        zbuf, bary, dists = _evaluate_dense(records, inv_len2, q, fq, x, y, inside, geometry)

    shape = (b, n, h, w, k)
    return Fragments(
        pix_to_face=selection.face.reshape(shape),
        zbuf=zbuf.reshape(shape),
        bary_coords=bary.reshape(*shape, 3),
        dists=dists.reshape(shape),
        inside=selection.inside.reshape(shape),
        blur_sigma=float(blur_sigma),
        is_perspective=setup.is_perspective,
    )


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
