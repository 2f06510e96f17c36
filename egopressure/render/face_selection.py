"""Which K faces each pixel keeps, without autograd: the `Selection`, the
slot picking shared with the brute-force path (`pick_slots`) and the tiled
search (`select_tiled`), steps 2 and 3 of the rasterizer (the whole
algorithm: `egopressure.render.rasterize`).

Coarse pass (no autograd): every face box, grown by the blur radius, is
binned into the `tile_size` x `tile_size` screen tiles it overlaps, less
the tiles that no pixel of the face's reach can touch (a linear function
peaks at a corner of the tile); the (tile, face) pairs are sorted by tile
into candidate lists. Tiles are grouped by candidate count into chunks of
at most `max_pairs_per_chunk` (and `_FINE_CHUNK_PAIRS`) (pixel,
candidate) pairs, which bounds memory and the padding of the candidate
lists.

Fine pass (no autograd): per chunk, the four functions are evaluated for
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
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from egopressure.render.face_setup import PAD_EDGE, FaceSetup, RasterSettings


@dataclass(frozen=True)
class Selection:
    """The K slots of every pixel, before differentiable evaluation.

    face: (I * H * W, K) long, face index into the mesh's F faces, -1 = empty.
    inside: (I * H * W, K) bool, the pixel centre is inside the face.
    """

    face: Tensor
    inside: Tensor


def empty_selection(setup: FaceSetup, k: int, device, spare_rows: int = 0) -> Selection:
    """A selection of every pixel of `setup` (plus `spare_rows`) with all K slots empty."""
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
    out = empty_selection(setup, k, device, spare_rows=1)  # the last row takes pixels beyond the image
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
    return torch.where((pix >= lo) & (pix <= hi), val, torch.full_like(val, PAD_EDGE))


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
