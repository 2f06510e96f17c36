"""A vectorised numpy z-buffer rasterizer for the simulator (not differentiable).

The simulator's own rendering path, deliberately independent of
`egopressure.render` (fitting is never tested against its own renderer).

Triangles are tested at arbitrary *sample positions*: the pixel grid of an
output image gives, for each output pixel, the point of the "ideal plane" at
which the scene is sampled. For a distorted camera that plane is the ideal
pinhole image and the samples are `SensorModel.ideal` (the undistorted pixel
centres), so straight triangles of the pinhole projection are tested exactly
where each distorted pixel looks; for the pad's orthographic views the plane is
the pad plane itself. Candidate output pixels of a triangle come from the
bounding box of its vertices in the *output* image (with a margin for the
slight curvature of edges under distortion).

Coverage rule: a sample is inside a triangle when all three barycentrics are
>= 0; the nearest triangle (smallest depth) wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Fragments:
    """Per-pixel result of `rasterize` for an (H, W) image.

    - `face` (H, W) int32: index of the front-most face, -1 where empty;
    - `bary` (H, W, 3) float32: barycentric weights of that face's vertices
      (perspective-correct when the rasterization was perspective);
    - `depth` (H, W) float32: interpolated depth of the front-most face
      (camera Z in metres for a perspective view), +inf where empty.
    """

    face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        """(H, W) bool: pixels covered by a face."""
        return self.face >= 0

    def interpolate(self, attr: np.ndarray, faces: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Interpolate a per-vertex attribute (V, C) to the pixels: (H, W, C);
        `fill` where empty."""
        attr = np.asarray(attr)
        H, W = self.face.shape
        out = np.full((H, W, attr.shape[1]), fill, dtype=np.float32)
        m = self.covered
        if m.any():
            tri = faces[self.face[m]]
            b = self.bary[m]
            out[m] = (attr[tri] * b[..., None]).sum(axis=1)
        return out


def empty_fragments(H: int, W: int) -> Fragments:
    return Fragments(np.full((H, W), -1, np.int32), np.zeros((H, W, 3), np.float32),
                     np.full((H, W), np.inf, np.float32))


def rasterize(samples: np.ndarray, tri_plane: np.ndarray, tri_out: np.ndarray, depth: np.ndarray,
              faces: np.ndarray, perspective: bool = True, margin: float = 0.35,
              cull_backfaces: bool | np.ndarray = False, plane_to_out=None, max_bbox_px: int = 1024,
              max_splits: int = 6, sample_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> Fragments:
    """Z-buffer rasterization of a triangle mesh at arbitrary sample positions.

    - `samples` (H, W, 2): position of each output pixel's sample in the plane
      of `tri_plane` (for a camera: ideal pinhole pixels, `SensorModel.ideal`);
    - `tri_plane` (V, 2): vertex positions in that plane;
    - `tri_out` (V, 2): vertex positions in output pixels (u = column, v =
      row), for the candidate bounding boxes (the distorted projection);
    - `depth` (V,): per-vertex depth (camera Z in metres, > 0 for visible
      vertices; any monotonic "nearer is smaller" key for orthographic views);
    - `faces` (F, 3) int vertex indices;
    - `perspective`: interpolate depth and barycentrics perspective-correctly
      (1/Z linear in the image); False for orthographic views;
    - `margin`: pixels added around each face's output bounding box (edges of
      a distorted triangle bow slightly outside its vertices' box);
    - `cull_backfaces`: drop faces whose plane projection is clockwise (faces
      are counter-clockwise seen from outside; image v points down); a bool
      (F,) array culls only the faces it marks;
    - `plane_to_out`: maps plane points (N, 2) to output pixels (N, 2); when
      given, faces whose output bounding box exceeds `max_bbox_px` pixels are
      split (up to `max_splits` times, in the plane, exactly: barycentrics are
      composed back to the original face) so long slivers near the camera do
      not enumerate huge boxes;
    - `sample_bounds`: (lo (2,), hi (2,)), the plane-space bounding box of
      `samples`. Faces outside it are culled; with `plane_to_out`, a face
      reaching more than 10 % beyond it (where a lens model's distortion
      polynomial is no longer meaningful, so `tri_out` cannot be trusted) is
      treated as covering the whole image and split until its pieces are
      either inside the trusted region or culled.

    Faces with a vertex at depth <= 0 (behind a perspective camera) are skipped.
    """
    H, W = samples.shape[:2]
    faces = np.asarray(faces, dtype=np.int64)
    tri_plane = np.asarray(tri_plane, dtype=np.float64)
    tri_out = np.asarray(tri_out, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.float64)
    P = tri_plane[faces]  # (F, 3, 2)
    e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep = np.abs(det) > 1e-12
    if perspective:
        keep &= (depth[faces] > 1e-6).all(axis=1)
    cull = np.broadcast_to(np.asarray(cull_backfaces, dtype=bool), (len(faces),))
    back = det > 0 if perspective else det < 0
    keep &= ~(cull & back)
    O = tri_out[faces]
    keep &= ~((O[..., 0].max(1) < -margin) | (O[..., 1].max(1) < -margin) | (O[..., 0].min(1) > W - 1 + margin)
              | (O[..., 1].min(1) > H - 1 + margin))
    if sample_bounds is not None:
        s_lo = np.asarray(sample_bounds[0], dtype=np.float64) - margin
        s_hi = np.asarray(sample_bounds[1], dtype=np.float64) + margin
        pad = 0.1 * (s_hi - s_lo)
        t_lo, t_hi = s_lo - pad, s_hi + pad

        def outside_samples(Pf):
            return ((Pf.max(axis=1) < s_lo) | (Pf.min(axis=1) > s_hi)).any(axis=1)

        def untrusted(Pf):
            return ((Pf < t_lo) | (Pf > t_hi)).any(axis=(1, 2))

        whole = np.array([[-margin, -margin], [W - 1 + margin, -margin], [-margin, H - 1 + margin]])
        keep &= ~outside_samples(P)
    fid = np.flatnonzero(keep)
    P, O = P[fid], O[fid]
    B = np.broadcast_to(np.eye(3), (len(fid), 3, 3)).copy()  # corner barycentrics w.r.t. the original face
    if sample_bounds is not None:
        if plane_to_out is None:
            raise ValueError("rasterize: sample_bounds needs plane_to_out (to split untrusted faces)")
        bad = untrusted(P)
        O = O.copy()
        O[bad] = whole
    if plane_to_out is not None:
        for _ in range(max_splits):
            lo, hi = _clipped_box(O, margin, W, H)
            area = np.prod(np.maximum(hi - lo + 1, 0), axis=1)
            big = area > max_bbox_px
            if not big.any():
                break
            Pb, Bb = P[big], B[big]
            mp = 0.5 * (Pb[:, [0, 1, 2]] + Pb[:, [1, 2, 0]])  # m01, m12, m20
            mb = 0.5 * (Bb[:, [0, 1, 2]] + Bb[:, [1, 2, 0]])
            mo = np.asarray(plane_to_out(mp.reshape(-1, 2)), dtype=np.float64).reshape(-1, 3, 2)
            corners_p = np.concatenate([Pb, mp], axis=1)  # a b c m01 m12 m20
            corners_b = np.concatenate([Bb, mb], axis=1)
            corners_o = np.concatenate([O[big], mo], axis=1)
            kids = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]])
            nP = corners_p[:, kids].reshape(-1, 3, 2)
            nB = corners_b[:, kids].reshape(-1, 3, 3)
            nO = corners_o[:, kids].reshape(-1, 3, 2)
            nf = np.repeat(fid[big], 4)
            P = np.concatenate([P[~big], nP])
            B = np.concatenate([B[~big], nB])
            O = np.concatenate([O[~big], nO])
            fid = np.concatenate([fid[~big], nf])
            if sample_bounds is not None:
                bad = untrusted(P)
                O[bad] = whole
                inview = ~outside_samples(P)
            else:
                inview = np.ones(len(P), bool)
            inview &= ~((O[..., 0].max(1) < -margin) | (O[..., 1].max(1) < -margin)
                        | (O[..., 0].min(1) > W - 1 + margin) | (O[..., 1].min(1) > H - 1 + margin))
            P, B, O, fid = P[inview], B[inview], O[inview], fid[inview]
    if len(fid) == 0:
        return empty_fragments(H, W)
    lo, hi = _clipped_box(O, margin, W, H)
    size = hi - lo + 1
    ok = (size > 0).all(axis=1)
    if not ok.all():
        P, B, lo, size, fid = P[ok], B[ok], lo[ok], size[ok], fid[ok]
    if len(fid) == 0:
        return empty_fragments(H, W)
    # Barycentrics b1, b2 as affine functions of the sample position, per (sub)face.
    p0 = P[:, 0]
    e1, e2 = P[:, 1] - p0, P[:, 2] - p0
    inv = 1.0 / (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    c1 = np.stack([e2[:, 1] * inv, -e2[:, 0] * inv], axis=1)  # b1 = c1 . (s - p0)
    c2 = np.stack([-e1[:, 1] * inv, e1[:, 0] * inv], axis=1)  # b2 = c2 . (s - p0)
    w = size[:, 0]
    n = w * size[:, 1]
    total = int(n.sum())
    sub = np.repeat(np.arange(len(fid)), n)
    local = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(n) - n, n)
    wr = w[sub]
    v = local // wr
    u = lo[sub, 0] + (local - v * wr)
    v += lo[sub, 1]
    pid = v * W + u
    s = samples.reshape(-1, 2)[pid]
    dx = s[:, 0] - p0[sub, 0]
    dy = s[:, 1] - p0[sub, 1]
    b1 = c1[sub, 0] * dx + c1[sub, 1] * dy
    b2 = c2[sub, 0] * dx + c2[sub, 1] * dy
    inside = (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1.0)
    if not inside.any():
        return empty_fragments(H, W)
    sub, pid, b1, b2 = sub[inside], pid[inside], b1[inside], b2[inside]
    bs = np.stack([1.0 - b1 - b2, b1, b2], axis=1)
    b = np.einsum("nk,nkj->nj", bs, B[sub])  # screen-space barycentrics of the original face
    face = fid[sub]
    zf = depth[faces[face]]
    if perspective:
        bw = b / zf
        z = 1.0 / bw.sum(axis=1)
        b = bw * z[:, None]
    else:
        z = (b * zf).sum(axis=1)
    # Z-buffer: sort by pixel, then depth (one argsort of a combined key), keep the first per pixel.
    zmin, zmax = float(z.min()), float(z.max())
    key = pid + (z - zmin) * (0.999 / (zmax - zmin) if zmax > zmin else 0.0)
    order = np.argsort(key, kind="stable")
    ps = pid[order]
    first = np.empty(len(ps), dtype=bool)
    first[0] = True
    np.not_equal(ps[1:], ps[:-1], out=first[1:])
    sel = order[first]
    face_img = np.full(H * W, -1, np.int32)
    bary_img = np.zeros((H * W, 3), np.float32)
    depth_img = np.full(H * W, np.inf, np.float32)
    face_img[pid[sel]] = face[sel]
    bary_img[pid[sel]] = b[sel]
    depth_img[pid[sel]] = z[sel]
    return Fragments(face_img.reshape(H, W), bary_img.reshape(H, W, 3), depth_img.reshape(H, W))


def _clipped_box(O: np.ndarray, margin: float, W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre bounding boxes (lo, hi) (F, 2) int of triangles O (F, 3, 2), clipped to the image."""
    big = float(max(W, H) + 10)
    lo = np.clip(np.floor(O.min(axis=1) - margin + 1.0), 0, big).astype(np.int64)  # first centre >= min - margin
    hi = np.clip(np.floor(O.max(axis=1) + margin), -1, [W - 1, H - 1]).astype(np.int64)
    return lo, hi


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3), unit length, of a mesh with
    counter-clockwise (outward) faces. `verts` (V, 3), `faces` (F, 3)."""
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


def grid_samples(H: int, W: int) -> np.ndarray:
    """(H, W, 2) sample positions of an undistorted pixel grid (u, v)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return np.stack([u, v], axis=-1)


__all__ = ["Fragments", "empty_fragments", "grid_samples", "rasterize", "vertex_normals"]
