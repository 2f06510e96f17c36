"""A face-box candidate search for the rasterizer, tuned for the fitting stages
(hand-centred crops, where the hand's faces cover a few pixels each).

`egopressure.render.MeshRasterizer` bins faces into screen tiles and tests
every pixel of a tile against every face binned there; its cost follows
pixels x faces-per-tile. The hand in a hand-centred crop is the opposite
regime: ~800 front faces of 1-6 pixels each, so most of a tile's candidates
miss most of its pixels. `FaceBoxRasterizer` inverts the search: each face
enumerates the pixels of its own box, the edge and depth functions are
evaluated once per (face, pixel) pair, and the K nearest per pixel are kept
(K = 1: a scatter-min; K > 1: a segmented sort).

Contour restriction (soft mode with back-face culling and K = 1): a pixel
that some face covers takes the nearest covering face, whatever the blur;
only uncovered pixels need the blurred candidates, and the face nearest to
an uncovered pixel is one on the silhouette. So every front face is searched
over its unblurred box, and only *contour* faces (front faces with a culled
or missing neighbour across an edge) over their blur-grown box. On the hand
that is ~15 % of the faces and cuts the pairs by ~3x. The result equals the
full search except that a pixel just outside an inner contour that the
full search would also have given to an interior face gets a contour face
(both lie within the blur radius; the coverage differs below `blur_eps`).

It shares `setup_faces` (projection, culling, edge functions) and
`evaluate_fragments` (the differentiable part) with the tiled rasterizer and
replaces only `select`, as `egopressure.render.brute_force` does. Faces with
very large boxes (a mesh close to the camera) fall back to the tiled search.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from egopressure.render.cameras import Cameras
from egopressure.render.face_selection import Selection, select_tiled
from egopressure.render.face_setup import FaceSetup, RasterSettings, setup_faces
from egopressure.render.fragments import Fragments
from egopressure.render.rasterize import MeshRasterizer, evaluate_fragments

_ADJ_CACHE: dict[tuple, np.ndarray] = {}


def selection_key(val: Tensor, min_edge: Tensor, offset: Tensor) -> Tensor:
    """The renderer's slot order, smaller first: faces covering the pixel by
    their plane depth key (`val[..., 3]`), then faces within the blur radius
    by their distance beyond the edge lines, behind them (`offset` exceeds
    any depth key). val (P, 4), min_edge (P,), offset (P,)."""
    return torch.where(min_edge >= 0, val[:, 3], offset - min_edge)


def face_adjacency(faces: np.ndarray) -> np.ndarray:
    """(F, 3) id of the face across edge e (vertex e -> e + 1) of each face, -1
    on a boundary edge (numpy, cached per topology)."""
    f = np.asarray(faces, dtype=np.int64)
    key = (f.shape, hash(f.tobytes()))
    if key in _ADJ_CACHE:
        return _ADJ_CACHE[key]
    a, b = f, np.roll(f, -1, axis=1)  # edge e: f[:, e] -> f[:, e + 1]
    lo, hi = np.minimum(a, b).ravel(), np.maximum(a, b).ravel()
    code = lo * (f.max() + 1) + hi
    order = np.argsort(code, kind="stable")
    sc = code[order]
    adj = np.full(code.shape, -1, dtype=np.int64)
    same = np.flatnonzero(sc[1:] == sc[:-1])  # consecutive half-edges of one undirected edge
    i, j = order[same], order[same + 1]
    adj[i], adj[j] = j // 3, i // 3
    adj = adj.reshape(-1, 3)
    _ADJ_CACHE[key] = adj
    return adj


def _enumerate_pairs(face_ids: Tensor, box: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(face, col, row) for every pixel of each face's box (j0, j1, i0, i1)."""
    device = face_ids.device
    j0, j1, i0, i1 = box.unbind(-1)
    nw, nh = (j1 - j0 + 1).clamp_min(0), (i1 - i0 + 1).clamp_min(0)
    n = nw * nh
    total = int(n.sum())
    rep = torch.repeat_interleave(torch.arange(face_ids.numel(), device=device), n, output_size=total)
    local = torch.arange(total, device=device) - (torch.cumsum(n, 0) - n)[rep]
    nw_r = nw[rep]
    return face_ids[rep], j0[rep] + local % nw_r, i0[rep] + local // nw_r


def _evaluate_pairs(setup: FaceSetup, f: Tensor, col: Tensor, row: Tensor) -> tuple[Tensor, Tensor]:
    """Edge functions (P, 3) and the plane depth key (P,) of (face, pixel) pairs."""
    cf = setup.coef[f]  # (P, 4, 3): rows = 3 edges + depth key; cols = a, b, c
    x = (col.to(cf.dtype) + 0.5)[:, None]
    y = (row.to(cf.dtype) + 0.5)[:, None]
    val = cf[..., 0] * x + cf[..., 1] * y + cf[..., 2]
    return val, val[:, :3].amin(-1)


def _scatter_nearest(n_pix: int, pixel: Tensor, key: Tensor, f: Tensor) -> Tensor:
    """(P,) bool: the pair with the smallest key of its pixel (ties: larger face id)."""
    best = torch.full((n_pix,), float("inf"), dtype=key.dtype, device=key.device)
    best = best.scatter_reduce(0, pixel, key, reduce="amin", include_self=True)
    win = key == best[pixel]
    fid = torch.full((n_pix,), -1, dtype=torch.long, device=key.device)
    fid = fid.scatter_reduce(0, pixel[win], f[win], reduce="amax", include_self=True)
    return win & (fid[pixel] == f)


def _unblurred_boxes(setup: FaceSetup, faces_flat: Tensor) -> Tensor:
    """(U, 4) first/last pixel column and row whose centres lie in the face box."""
    h, w = setup.image_size
    xy = setup.face_xy.detach().reshape(-1, 3, 2)[faces_flat]
    lo, hi = xy.amin(1), xy.amax(1)
    j0 = (lo[:, 0] - 0.5).ceil().clamp(0, w - 1).long()
    j1 = (hi[:, 0] - 0.5).floor().clamp(-1, w - 1).long()
    i0 = (lo[:, 1] - 0.5).ceil().clamp(0, h - 1).long()
    i1 = (hi[:, 1] - 0.5).floor().clamp(-1, h - 1).long()
    return torch.stack([j0, j1, i0, i1], -1)


def select_face_boxes(setup: FaceSetup, settings: RasterSettings, topology: Tensor | None = None,
                      max_pairs: int = 1 << 23) -> Selection:
    """The K nearest covering (or blur-near) faces of every pixel, searching
    each face's own pixel box. `topology` (F, 3), the mesh faces, enables the
    contour restriction (see the module docstring; K = 1, soft, back-face
    culling). Returns a `Selection` as the renderer's ((I*H*W, K) face index
    into the mesh's F faces, -1 empty; inside flags)."""
    sel = _select_global(setup, settings, topology, max_pairs)
    if sel is None:
        return select_tiled(setup, settings)
    face = torch.where(sel.face >= 0, sel.face % max(setup.num_faces, 1), sel.face)
    return Selection(face, sel.inside)


def _select_global(setup: FaceSetup, settings: RasterSettings, topology: Tensor | None,
                   max_pairs: int) -> Selection | None:
    """`select_face_boxes` with face ids into the I * F setup faces; None if
    the pairs exceed `max_pairs` (the caller falls back to the tiles)."""
    h, w = setup.image_size
    k, r = settings.faces_per_pixel, settings.blur_radius
    device = setup.coef.device
    n_img, n_f = setup.num_images, setup.num_faces
    n_pix = n_img * h * w
    face_out = torch.full((n_pix, k), -1, dtype=torch.long, device=device)
    inside_out = torch.zeros((n_pix, k), dtype=torch.bool, device=device)
    used = setup.valid.reshape(-1).nonzero().squeeze(1)
    if used.numel() == 0:
        return Selection(face_out, inside_out)

    contour_mode = topology is not None and k == 1 and r > 0 and settings.cull_backfaces
    if contour_mode:
        # Hard pass: every front face over its own box.
        f, col, row = _enumerate_pairs(used, _unblurred_boxes(setup, used))
        if f.numel() > max_pairs:
            return None
        val, min_edge = _evaluate_pairs(setup, f, col, row)
        hit = min_edge >= 0
        f, key = f[hit], val[hit, 3]
        pixel = ((f // n_f) * h + row[hit]) * w + col[hit]
        covered = torch.zeros(n_pix, dtype=torch.bool, device=device)
        if pixel.numel():
            sel = _scatter_nearest(n_pix, pixel, key, f)
            face_out[pixel[sel], 0] = f[sel]
            inside_out[pixel[sel], 0] = True
            covered[pixel] = True
        # Soft pass: contour faces over their grown box, uncovered pixels only.
        adj = torch.as_tensor(face_adjacency(topology.detach().cpu().numpy()), device=device)
        front = setup.valid  # (I, F)
        nb_front = front[:, adj.clamp_min(0)] & (adj >= 0)[None]  # (I, F, 3)
        contour = (front & ~nb_front.all(-1)).reshape(-1).nonzero().squeeze(1)
        if contour.numel() == 0:
            return Selection(face_out, inside_out)
        f, col, row = _enumerate_pairs(contour, setup.bbox[contour])
        pixel = ((f // n_f) * h + row) * w + col
        free = ~covered[pixel]
        f, col, row, pixel = f[free], col[free], row[free], pixel[free]
        val, min_edge = _evaluate_pairs(setup, f, col, row)
        near = min_edge >= -r
        f, pixel, min_edge = f[near], pixel[near], min_edge[near]
        if pixel.numel():
            key = selection_key(val[near], min_edge, setup.key_offset[f])
            sel = _scatter_nearest(n_pix, pixel, key, f)
            face_out[pixel[sel], 0] = f[sel]
        return Selection(face_out, inside_out)

    f, col, row = _enumerate_pairs(used, setup.bbox[used])
    if f.numel() > max_pairs:
        return None
    val, min_edge = _evaluate_pairs(setup, f, col, row)
    keep = min_edge >= -r
    key = selection_key(val, min_edge, setup.key_offset[f]) if r > 0 else val[:, 3]
    f, key, min_edge = f[keep], key[keep], min_edge[keep]
    pixel = ((f // n_f) * h + row[keep]) * w + col[keep]
    if pixel.numel() == 0:
        return Selection(face_out, inside_out)
    if k == 1:
        sel = _scatter_nearest(n_pix, pixel, key, f)
        face_out[pixel[sel], 0] = f[sel]
        inside_out[pixel[sel], 0] = min_edge[sel] >= 0
        return Selection(face_out, inside_out)
    # K > 1: sort by key, then stably by pixel; rank within each pixel's run.
    order = torch.argsort(key, stable=True)
    order = order[torch.argsort(pixel[order], stable=True)]
    ps = pixel[order]
    counts = torch.bincount(ps, minlength=n_pix)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(ps.numel(), device=device) - starts[ps]
    ok = rank < k
    face_out[ps[ok], rank[ok]] = f[order][ok]
    inside_out[ps[ok], rank[ok]] = min_edge[order][ok] >= 0
    return Selection(face_out, inside_out)


class FaceBoxRasterizer(MeshRasterizer):
    """`MeshRasterizer` with the face-box candidate search (see the module
    docstring): same call and `Fragments`, faster for small faces.
    `contour=True` enables the contour restriction where it applies."""

    def __init__(self, settings: RasterSettings | None = None, contour: bool = True) -> None:
        super().__init__(settings)
        self.contour = contour

    def __call__(self, verts: Tensor, faces: Tensor, cameras: Cameras) -> Fragments:
        setup = setup_faces(verts, faces, cameras, self.settings)
        topo = torch.as_tensor(faces) if self.contour else None
        with torch.no_grad():
            selection = select_face_boxes(setup, self.settings, topo)
        return evaluate_fragments(setup, selection, self.settings.blur_sigma)


__all__ = ["FaceBoxRasterizer", "face_adjacency", "select_face_boxes"]
