"""Tile-binned differentiable mesh rasterizer in pure torch.

Why it is written here: the fitting stages need a differentiable rasterizer
that runs on CPU and on CUDA from the same code, and none of the usual ones
fits. PyTorch3D, Kaolin (DIB-R) and nvdiffrast ship no CPU wheels for this
torch (PyTorch3D's CPU path is also brute force over pixels x faces); they
need a CUDA toolchain at install time. This module is plain torch tensor code:
the device follows the inputs, and the same tests run everywhere.

Algorithm (per frame b and view n, all of them batched together):

1. Setup (`egopressure.render.face_setup`): project the vertices, cull the
   faces that cannot be seen, and turn each surviving face into four linear
   functions of the pixel position: its three edge distances (pixels,
   positive inside) and a depth key (smaller = nearer).
2. Coarse pass (`egopressure.render.face_selection`, no autograd): bin every
   face box, grown by the blur radius, into the screen tiles it can reach.
3. Fine pass (`egopressure.render.face_selection`, no autograd): per chunk of
   tiles, pick the K slots of every pixel among its tile's candidates: the
   covering faces nearest in depth first (the z-buffer), then, in soft mode,
   the faces within the blur radius, nearest to the pixel first.
4. Evaluation (autograd, this module): only the selected (pixel, face)
   pairs are evaluated again from the differentiable vertex positions:
   barycentrics, perspective-correct depth, and the signed squared distance
   to the face boundary (`_PairEvaluation`: cache-sized chunks of pairs,
   field-major face records gathered per chunk and written straight into
   the dense fields; its hand-written backward keeps only each pair's
   nearest edge, recomputes the barycentric terms chunk by chunk, and skips
   the outputs that get no gradient, e.g. the barycentrics under silhouette
   and depth shading). Forward and backward cost O(covered pixels x K), not
   O(pixels x faces).

Host syncs: the coarse pass reads a few sizes (pair count, chunk bounds) back
from the device; nothing else leaves it.

`egopressure.render.brute_force` runs the same selection over all pixels x
faces; it is the reference for the tiles and the speed baseline.
"""

from __future__ import annotations

import torch
from torch import Tensor

from egopressure.render.cameras import Cameras
from egopressure.render.face_selection import Selection, select_tiled
from egopressure.render.face_setup import FaceSetup, RasterSettings, cross_xy, setup_faces
from egopressure.render.fragments import Fragments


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
    area2 = cross_xy(ex0[..., :1], ey0[..., :1], -ex0[..., 2:], -ey0[..., 2:])  # (I, F, 1)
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
