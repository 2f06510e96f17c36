"""Root and orientation of the init hand from the static views' depth.

Every static camera is RGB-D. The hand's depth pixels of all views, taken
where the view's hand mask says "hand", form one world point cloud of the
visible hand surface; fitting the MANO-format hand (at the regressor's pose)
to it fixes the translation, which the per-view 2D keypoints of a small
regressor get wrong by centimetres.

`hand_points_world` (one view): valid depth pixels are back-projected with
the depth intrinsics, moved to the world, kept when they lie above the pad
(z < -`min_height_m`, the pad is z = 0) inside the workspace, projected into
the colour view (distortion applied) and kept when they land inside the
view's mask eroded by `erode_px` (mixed pixels at the silhouette and the
mask's own edge errors are left out). The camera centre of each point is
kept: only mesh vertices facing that camera may explain it.

`fit_rigid_to_points` (one frame): the posed hand's vertices (articulation
fixed) are moved rigidly, rotation about the wrist joint then translation,

    min_{r, t}  sum_i rho( n_j . (p_i - v_j(r, t)) )^2 + w_pt |p_i - v_j|^2 terms

with v_j the nearest front-facing vertex of p_i (ICP: correspondences
re-found each outer iteration; soft-l1 loss whose scale shrinks from
`scale_start_m` to `scale_end_m`, minimised per iteration by
iteratively reweighted Gauss-Newton, `_irls_gauss_newton`: the 6 unknowns
make each step one 6 x 6 solve, where scipy's least_squares spent most of
its time in per-evaluation overhead and SVDs). Before the
first iteration the translation moves the front-facing vertices' median
onto the points' (the keypoint root may be centimetres off). The robust cost
of the final correspondences ranks candidate orientations (the stage tries
every used view's regressor pose). Mesh vertices and normals are passed as
dense surface samples (`surface_samples`, `sample_surface`: vertices, edge
midpoints, face centroids) so that point-to-sample distances are not biased
by the 7 mm vertex spacing.

`fit_mano_to_clouds` (all frames at once): articulation (a change in the
first PCA directions), orientation and translation fitted to the clouds and
to every used view's mask (vertices outside a mask are pulled in: what keeps
fingers that no depth point explains where the views see them), L-BFGS-B
with correspondences re-found per round. The terms of all frames are one
batch of tensor operations (the surface samples one sparse product, every
frame's views one projection and one grid_sample): 1.8x faster than the
per-frame loop it replaced (16.5 -> 9.0 s for a 14-frame sequence of the
init benchmark, 1 CPU thread).

Units: metres, radians; world frame (pad top z = 0, the hand at z < 0).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from egopressure.rig.camera import CameraCalibration


@dataclass(frozen=True)
class HandCloud:
    """Hand surface points of one frame over all views.

    `points` (N, 3) world metres; `centers` (V, 3) camera centres of the views
    that gave points; `view` (N,) int index into `centers` per point."""

    points: np.ndarray
    centers: np.ndarray
    view: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


_RAYS: dict = {}


def hand_points_world(depth_mm: np.ndarray, calib: CameraCalibration, mask: np.ndarray,
                      erode_px: int = 2, min_height_m: float = 0.004,
                      workspace_m: tuple[float, float, float] = (0.30, 0.30, 0.40)) -> np.ndarray:
    """World points (N, 3) metres of the depth pixels of one static view that
    land inside `mask` (H, W) bool (eroded by `erode_px`) and lie above the pad.

    `depth_mm` (Hd, Wd) uint16 in the depth sensor's frame (`SequenceFrames.depth`)."""
    from egopressure.rig.registration import depth_pixel_rays

    c, d = calib.color, calib.depth
    if depth_mm.shape != (d.height, d.width):
        raise ValueError(f"depth image is {depth_mm.shape}, depth intrinsics say {(d.height, d.width)}")
    if mask.shape != (c.height, c.width):
        raise ValueError(f"mask is {mask.shape}, colour intrinsics say {(c.height, c.width)}")
    m = mask.astype(np.uint8)
    if erode_px > 0:
        m = cv2.erode(m, np.ones((2 * erode_px + 1, 2 * erode_px + 1), np.uint8))
    if not m.any():
        return np.zeros((0, 3))
    key = (calib.token, d)
    if key not in _RAYS:
        _RAYS[key] = depth_pixel_rays(d)
    rays = _RAYS[key]
    valid = depth_mm > 0
    p_d = rays[valid] * (depth_mm[valid].astype(np.float64) / 1000.0)[:, None]
    d2w = np.linalg.inv(calib.world_to_depth())
    pw = p_d @ d2w[:3, :3].T + d2w[:3, 3]
    hx, hy, hz = workspace_m
    keep = (pw[:, 2] < -min_height_m) & (pw[:, 2] > -hz) & (np.abs(pw[:, 0]) < hx) & (np.abs(pw[:, 1]) < hy)
    if not keep.any():
        return np.zeros((0, 3))
    pw, p_d = pw[keep], p_d[keep]
    pc = p_d @ calib.depth_to_color[:3, :3].T + calib.depth_to_color[:3, 3]
    front = pc[:, 2] > 1e-3
    pw, pc = pw[front], pc[front]
    if not len(pc):
        return np.zeros((0, 3))
    uv, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), c.K, c.dist)
    uv = np.floor(uv.reshape(-1, 2) + 0.5).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
    ok[ok] = m[uv[ok, 1], uv[ok, 0]] > 0
    return pw[ok]


def hand_cloud(points_per_view: dict[int, np.ndarray], centers: dict[int, np.ndarray],
               max_points_per_view: int = 1500, rng_seed: int = 0) -> HandCloud:
    """Join the views' points (a deterministic subsample of at most
    `max_points_per_view` each, so one close camera does not dominate)."""
    pts, idx, cen = [], [], []
    rng = np.random.default_rng(rng_seed)
    for v in sorted(points_per_view):
        p = np.asarray(points_per_view[v], np.float64).reshape(-1, 3)
        if not len(p):
            continue
        if len(p) > max_points_per_view:
            p = p[np.sort(rng.choice(len(p), max_points_per_view, replace=False))]
        idx.append(np.full(len(p), len(cen)))
        cen.append(np.asarray(centers[v], np.float64))
        pts.append(p)
    if not pts:
        return HandCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64))
    return HandCloud(np.concatenate(pts), np.stack(cen), np.concatenate(idx))


@dataclass(frozen=True)
class RigidFit:
    """`R` (3, 3) rotation about `pivot` then translation `t` (3,) applied to
    the input vertices; `cost` robust mean residual (m) of the final
    correspondences; `inliers` fraction of points within 3 x the final scale."""

    R: np.ndarray
    t: np.ndarray
    cost: float
    inliers: float

    def apply(self, x: np.ndarray, pivot: np.ndarray) -> np.ndarray:
        return (np.asarray(x) - pivot) @ self.R.T + pivot + self.t


def _correspond(verts: np.ndarray, normals: np.ndarray, cloud: HandCloud, min_facing: float = 0.0):
    """Per point the nearest vertex facing the point's camera: (index (N,), ok (N,) bool).
    (One k-d tree per camera over its facing vertices, built unbalanced: each tree is queried
    once, so the cheaper sliding-midpoint build pays.)"""
    N = len(cloud)
    j = np.zeros(N, np.int64)
    ok = np.zeros(N, bool)
    to_cam = cloud.centers[:, None, :] - verts[None]  # (C, S, 3)
    facing = np.einsum("sj,csj->cs", normals, to_cam)
    if min_facing:
        facing -= min_facing * np.linalg.norm(to_cam, axis=2)
    order = np.argsort(cloud.view, kind="stable")
    bounds = np.searchsorted(cloud.view[order], np.arange(len(cloud.centers) + 1))
    for c in range(len(cloud.centers)):
        sel = order[bounds[c]:bounds[c + 1]]
        if not len(sel):
            continue
        ids = np.flatnonzero(facing[c] > 0)
        if len(ids) < 4:
            continue
        _, k = cKDTree(verts[ids], balanced_tree=False, compact_nodes=False).query(cloud.points[sel])
        j[sel] = ids[k]
        ok[sel] = True
    return j, ok


def _skew(x: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices [x]x."""
    z = np.zeros(x.shape[:-1])
    return np.stack([np.stack([z, -x[..., 2], x[..., 1]], -1), np.stack([x[..., 2], z, -x[..., 0]], -1),
                     np.stack([-x[..., 1], x[..., 0], z], -1)], -2)


def _so3_right_jacobian(w: np.ndarray) -> np.ndarray:
    """Right Jacobian (3, 3) of the rotation vector w: exp(w + dw) = exp(w) exp(Jr(w) dw) to first order."""
    th = float(np.linalg.norm(w))
    K = _skew(np.asarray(w, np.float64))
    if th < 1e-6:
        return np.eye(3) - 0.5 * K + K @ K / 6.0
    return np.eye(3) - (1 - np.cos(th)) / th ** 2 * K + (th - np.sin(th)) / th ** 3 * K @ K


def _rigid_residuals(p: np.ndarray, A: np.ndarray, N: np.ndarray, pivot: np.ndarray, sw: float):
    """The ICP's residuals of y = (rotation vector w, translation t) (6,) and their
    Jacobian: correspondences p (M, 3) world, A (M, 3) their surface points
    relative to the pivot and N (M, 3) normals, both at the current rotation;
    the surface turned by E = exp(w) about the pivot, then moved by t:

        r = [ (q - E A) . E N  (M),  sw (q - E A)  (3M) ],  q = p - pivot - t

    with (E A) . (E N) = A . N (E orthogonal) and d(E x)/dw = -[E x]x E Jr(w).
    Returns (res, jac): y -> (4M,), y -> (4M, 6)."""
    AN = np.einsum("ij,ij->i", A, N)
    eye = np.eye(3)

    def res(y):
        E = Rotation.from_rotvec(y[:3]).as_matrix()
        q = p - pivot - y[3:]
        return np.concatenate([np.einsum("ij,ij->i", q, N @ E.T) - AN, sw * (q - A @ E.T).ravel()])

    def jac(y):
        E = Rotation.from_rotvec(y[:3]).as_matrix()
        EJ = E @ _so3_right_jacobian(y[:3])
        q = p - pivot - y[3:]
        En, Ea = N @ E.T, A @ E.T
        M = len(q)
        J = np.zeros((4 * M, 6))
        J[:M, :3] = np.cross(En, q) @ EJ  # q . (-[En]x E Jr) = (En x q) . E Jr
        J[:M, 3:] = -En
        # d(-E A) = [Ea]x E Jr: column k of [Ea]x EJ is Ea x EJ[:, k]
        J2 = J[M:].reshape(M, 3, 6)
        for k in range(3):
            J2[:, :, k] = sw * np.cross(Ea, EJ[:, k])
        J2[:, :, 3:] = -sw * eye
        return J

    return res, jac


def _irls_gauss_newton(res, x0: np.ndarray, jac, f_scale: float, max_steps: int = 10,
                       xtol: float = 1e-6) -> np.ndarray:
    """Minimise sum_i rho((r_i(x) / f_scale)^2) (rho the soft-l1 of scipy's least_squares,
    2 (sqrt(1 + z) - 1)) by Gauss-Newton on the IRLS weights rho'(z) = 1 / sqrt(1 + z): each step
    solves (J^T W J) dx = -J^T W r; a step that raises the cost is halved (up to 8 times), then
    the iteration stops. Stops when |dx| < xtol (1 + |x|). Returns x."""
    def cost(r):
        return float(np.sum(np.sqrt(1.0 + (r / f_scale) ** 2) - 1.0))

    x = np.asarray(x0, np.float64).copy()
    r = res(x)
    c = cost(r)
    for _ in range(max_steps):
        J = jac(x)
        w = 1.0 / np.sqrt(1.0 + (r / f_scale) ** 2)
        Jw = J * w[:, None]
        H = Jw.T @ J
        g = Jw.T @ r
        H[np.diag_indices_from(H)] += 1e-12 * max(float(np.trace(H)), 1e-30)
        try:
            dx = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        step = 1.0
        for _ in range(8):
            xn = x + step * dx
            rn = res(xn)
            cn = cost(rn)
            if cn <= c:
                break
            step *= 0.5
        else:
            break
        x, r, c = xn, rn, cn
        if np.linalg.norm(step * dx) < xtol * (1.0 + np.linalg.norm(x)):
            break
    return x


def fit_rigid_to_points(verts: np.ndarray, normals: np.ndarray, pivot: np.ndarray, cloud: HandCloud,
                        rotate: bool = True, iterations: int = 8, scale_start_m: float = 0.02,
                        scale_end_m: float = 0.004, point_weight: float = 0.1,
                        center_first: bool = True) -> RigidFit:
    """Rigid ICP of the posed hand (`verts`, `normals` (778, 3) world, `pivot`
    (3,) the wrist) to `cloud` (module docstring)."""
    verts = np.asarray(verts, np.float64)
    normals = np.asarray(normals, np.float64)
    pivot = np.asarray(pivot, np.float64)
    R = np.eye(3)
    t = np.zeros(3)
    if len(cloud) < 10:
        return RigidFit(R, t, np.inf, 0.0)
    if center_first:
        j, ok = _correspond(verts, normals, cloud)
        facing = np.unique(j[ok])
        if len(facing):
            t = np.median(cloud.points, 0) - np.median(verts[facing], 0)
    sw = np.sqrt(point_weight)
    scales = np.geomspace(scale_start_m, scale_end_m, max(iterations, 1))
    P = cloud.points
    x = np.concatenate([np.zeros(3), t])
    for it in range(iterations):
        Rx = Rotation.from_rotvec(x[:3]).as_matrix() @ R
        vw = (verts - pivot) @ Rx.T + pivot + x[3:]
        nw = normals @ Rx.T
        j, ok = _correspond(vw, nw, cloud)
        if ok.sum() < 10:
            break
        R = Rx
        res, jac = _rigid_residuals(P[ok], (verts[j[ok]] - pivot) @ R.T, normals[j[ok]] @ R.T, pivot, sw)
        t0 = x[3:].copy()
        if not rotate:
            y = _irls_gauss_newton(lambda y3: res(np.concatenate([np.zeros(3), y3])), t0,
                                   lambda y3: jac(np.concatenate([np.zeros(3), y3]))[:, 3:], scales[it])
            x = np.concatenate([np.zeros(3), y])
        else:
            x = _irls_gauss_newton(res, np.concatenate([np.zeros(3), t0]), jac, scales[it])
    Rf = Rotation.from_rotvec(x[:3]).as_matrix() @ R
    t = x[3:]
    vw = (verts - pivot) @ Rf.T + pivot + t
    j, ok = _correspond(vw, normals @ Rf.T, cloud)
    d = np.linalg.norm(P[ok] - vw[j[ok]], axis=1)
    s = scale_end_m
    cost = float(np.mean(2 * s * (np.sqrt(1 + (d / s) ** 2) - 1))) if len(d) else np.inf
    inl = float(np.mean(d < 3 * s)) if len(d) else 0.0
    # Points no vertex faces count as misses (a wrong orientation hides them).
    cost = cost * len(P) / max(ok.sum(), 1)
    return RigidFit(Rf, t, cost, inl * ok.mean())





# -- articulated fit to the clouds and silhouettes of all frames ------------------------


def surface_samples(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense barycentric sampling of the mesh surface: every vertex, every edge
    midpoint and every face centroid (point-to-vertex distances of a 7 mm mesh
    would otherwise bias the fit tangentially). Returns vertex ids (S, 3)
    int64 and weights (S, 3) (a sample is sum_k w_k v_ids_k)."""
    f = np.asarray(faces, np.int64)
    nv = int(f.max()) + 1
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1), axis=0)
    ids = np.concatenate([np.repeat(np.arange(nv)[:, None], 3, 1), np.concatenate([e, e[:, :1]], 1), f])
    w = np.concatenate([np.tile([1.0, 0.0, 0.0], (nv, 1)), np.tile([0.5, 0.5, 0.0], (len(e), 1)),
                        np.full((len(f), 3), 1.0 / 3.0)])
    return ids, w


def sample_surface(x, ids, w):
    """Surface samples (..., S, 3) of vertices x (..., V, 3) (numpy or torch; `surface_samples`)."""
    return (x[..., ids, :] * w[..., None]).sum(-2)


@dataclass(frozen=True)
class ViewEvidence:
    """One view's mask for the silhouette term of the articulated fit, cropped
    around the hand: `dist_px` (h, w) float32 distance (pixels) to the mask
    outside it (0 inside); `x0`, `y0` the crop's top-left colour pixel; the
    view's world -> colour `R` (3, 3), `T` (3,) and colour intrinsics `intr`."""

    dist_px: np.ndarray
    x0: int
    y0: int
    R: np.ndarray
    T: np.ndarray
    intr: object

    @staticmethod
    def from_mask(mask: np.ndarray, R, T, intr, grow_px: int = 1, margin_px: int = 40) -> "ViewEvidence":
        """From a (H, W) bool mask (grown by `grow_px`; crop margin `margin_px`)."""
        H, W = mask.shape
        ys, xs = np.nonzero(mask)
        if len(xs):
            x0, x1 = max(int(xs.min()) - margin_px, 0), min(int(xs.max()) + margin_px + 1, W)
            y0, y1 = max(int(ys.min()) - margin_px, 0), min(int(ys.max()) + margin_px + 1, H)
        else:
            x0, x1, y0, y1 = 0, W, 0, H
        m = mask[y0:y1, x0:x1].astype(np.uint8)
        if grow_px > 0:
            m = cv2.dilate(m, np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8))
        dist = cv2.distanceTransform((1 - m).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float32)
        return ViewEvidence(dist, x0, y0, np.asarray(R, np.float64), np.asarray(T, np.float64), intr)


class _StackedViews:
    """ViewEvidence as batched tensors (of one frame, or of all frames'
    views): one projection and one grid_sample for all of them (maps padded
    by edge replication). The projection runs in float32 (`dtype` is the
    output's): a silhouette term needs no finer than a micrometre, and it
    halves the term's time."""

    def __init__(self, evs: list[ViewEvidence], dtype):
        import torch

        h = max(e.dist_px.shape[0] for e in evs)
        w = max(e.dist_px.shape[1] for e in evs)
        maps = [cv2.copyMakeBorder(e.dist_px, 0, h - e.dist_px.shape[0], 0, w - e.dist_px.shape[1],
                                   cv2.BORDER_REPLICATE) for e in evs]
        self.dtype = dtype
        dtype = torch.float32
        self.maps = torch.as_tensor(np.stack(maps)[:, None]).to(dtype)
        self.h, self.w = h, w
        self.R = torch.as_tensor(np.stack([e.R for e in evs])).to(dtype)
        self.T = torch.as_tensor(np.stack([e.T for e in evs])).to(dtype)
        f = lambda k: torch.as_tensor(np.array([getattr(e.intr, k) for e in evs], np.float64)).to(dtype)[:, None]
        self.fx, self.fy, self.cx, self.cy = f("fx"), f("fy"), f("cx"), f("cy")
        d = np.zeros((len(evs), 8))
        for i, e in enumerate(evs):
            dd = np.asarray(e.intr.dist, np.float64).ravel()[:8]
            d[i, :len(dd)] = dd
        self.dist = torch.as_tensor(d).to(dtype)
        self.off = torch.as_tensor(np.array([[e.x0, e.y0] for e in evs], np.float64)).to(dtype)

    def outside_m(self, x):
        """Vertices (N, 3) world seen by every view, or (V, N, 3) one set per
        view -> (V, N) distance outside each view's mask, in metres at the
        point's depth."""
        import torch

        pc = torch.einsum("vij,nj->vni" if x.dim() == 2 else "vij,vnj->vni", self.R, x.to(self.R.dtype)) \
            + self.T[:, None]
        z = pc[..., 2].clamp_min(1e-4)
        a, b = pc[..., 0] / z, pc[..., 1] / z
        k1, k2, p1, p2, k3, k4, k5, k6 = (self.dist[:, i:i + 1] for i in range(8))
        r2 = a * a + b * b
        rad = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = a * rad + 2 * p1 * a * b + p2 * (r2 + 2 * a * a)
        yd = b * rad + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b
        u = self.fx * xd + self.cx - self.off[:, :1]
        v = self.fy * yd + self.cy - self.off[:, 1:]
        g = torch.stack([(u + 0.5) / self.w * 2 - 1, (v + 0.5) / self.h * 2 - 1], -1)[:, None]
        dpx = torch.nn.functional.grid_sample(self.maps, g, mode="bilinear", padding_mode="border",
                                              align_corners=False)[:, 0, 0]
        return (dpx * z / self.fx).to(self.dtype)


@dataclass(frozen=True)
class CloudFit:
    """Per frame: `full_pose` (T, 48), `transl` (T, 3), `point_rms_m` (T,) RMS
    point-to-surface distance of the inlier points after the fit (NaN: no fit),
    `fitted` (T,) bool."""

    full_pose: np.ndarray
    transl: np.ndarray
    point_rms_m: np.ndarray
    fitted: np.ndarray
    cost: np.ndarray | None = None
    """(T,) the final data terms (m^2, inf where not fitted): ranks fits of one frame from several starts."""


def fit_mano_to_clouds(layer, clouds: list[HandCloud | None], evidence: list[list[ViewEvidence]],
                       init_full_pose: np.ndarray, init_transl: np.ndarray, betas: np.ndarray,
                       components: np.ndarray, n_pca: int = 25, outer: int = 4, iterations: int = 25,
                       scale_m: float = 0.004, silhouette_weight: float = 1.0, pca_prior: float = 1e-7,
                       scale_start_m: float | None = None, pad_band_m: float = 0.0, pad_weight: float = 1.0,
                       max_points: int = 3000, intersection_weight: float = 0.0, intersection_sigma_mm: float = 0.5,
                       intersection_rounds: int = 4, maxfun_factor: float = 1.5, timer=None) -> CloudFit:
    """Articulated MANO fit of all frames to their clouds and silhouettes.

    Unknowns per frame: global orientation (3), an articulation change in the
    first `n_pca` PCA components (`components` (45, 45) rows) and the
    translation (3); betas fixed. Per outer iteration the correspondences
    (nearest front-facing surface sample of each point) are re-found, then
    L-BFGS-B minimises

        mean_i rho(n . (p_i - s_i)) + 0.05 |p_i - s_i|^2 terms          (points; n the normal of
                                                                   s_i where the round found it)
        + w_s mean_{views, vertices} rho(dist_px(uv) z / f)             (silhouettes)
        + pad_weight mean_vertices rho(max(z, 0))                       (the pad, z = 0)
        + intersection_weight L_insec                                    (self-intersection)
        + pca_prior |delta_pca|^2

    (rho soft-l1, its scale shrinking from `scale_start_m` to `scale_m` over
    the outer iterations; the silhouette term keeps fingers that no depth
    point explains inside every view's mask; vertices within `pad_band_m` of
    the pad are exempt, the masks having lost what lies that low; L_insec
    the pose stage's conical self-intersection penalty, mm^2, colliding
    triangle pairs re-detected per outer iteration: without it a hand whose
    lowest millimetres the masks and the depth lost, pressed flat on the pad,
    gets fingers fitted through each other). Frames with no cloud keep their
    initialization. `evidence[t]`: the used views' masks of frame t. Each
    L-BFGS-B run stops after `maxfun_factor` x `iterations` evaluations (the
    penalty's steep walls otherwise take the line search ~150). `timer` (an
    `egopressure.timing.Timer`) gets the collision detection's seconds."""
    import torch
    from scipy.optimize import minimize

    from egopressure.fit.intersection import PartFilter, detect_collisions, mesh_intersection_loss

    T = len(clouds)
    fp0 = np.asarray(init_full_pose, np.float64).reshape(T, 48)
    tr0 = np.asarray(init_transl, np.float64).reshape(T, 3)
    ok = np.array([c is not None and len(c) >= 30 and np.all(np.isfinite(fp0[t])) and np.all(np.isfinite(tr0[t]))
                   for t, c in enumerate(clouds)])
    out_fp, out_tr = fp0.copy(), tr0.copy()
    rms = np.full(T, np.nan)
    if not ok.any():
        return CloudFit(out_fp, out_tr, rms, ok, np.full(T, np.inf))
    idx = np.nonzero(ok)[0]
    B = len(idx)
    dt = torch.float64
    betas_t = torch.as_tensor(np.tile(np.asarray(betas, np.float64).reshape(1, 10), (B, 1)))
    comp = torch.as_tensor(np.array(components, np.float64)[:n_pca])
    art0 = torch.as_tensor(fp0[idx, 3:])
    faces = np.asarray(layer.model.faces)
    faces_t = torch.as_tensor(np.array(faces, np.int64))
    part_filter = PartFilter(layer.model) if intersection_weight > 0 else None
    sid, sw_ = surface_samples(faces)
    S, NV = len(sid), int(sid.max()) + 1
    # Surface samples as one sparse (S, 778) matrix: a product for all frames, and its backward
    # is another (indexing the vertices per correspondence is twice as slow).
    W = torch.sparse_coo_tensor(torch.as_tensor(np.stack([np.repeat(np.arange(S), 3), sid.ravel()])),
                                torch.as_tensor(sw_.ravel()), (S, NV), check_invariants=True).coalesce()
    sid, sw_ = torch.as_tensor(sid), torch.as_tensor(sw_)

    def samples(x):
        """Vertices (B, 778, 3) -> surface samples (B * S, 3), frame-major."""
        return torch.sparse.mm(W, x.permute(1, 0, 2).reshape(NV, -1)).reshape(S, B, 3).permute(1, 0, 2).reshape(-1, 3)
    rng = np.random.default_rng(0)
    clouds_b = []
    for t in idx:
        c = clouds[t]
        if len(c) > max_points:
            keep = np.sort(rng.choice(len(c), max_points, replace=False))
            c = HandCloud(c.points[keep], c.centers, c.view[keep])
        clouds_b.append(c)
    # Every frame's views in one stack; `view_frame` (Vt,) the frame (index into idx) of each.
    evs = [e for t in idx for e in evidence[t]]
    views = _StackedViews(evs, dt) if evs else None
    n_views = np.array([len(evidence[t]) for t in idx])
    view_frame = torch.as_tensor(np.repeat(np.arange(B), n_views))
    n_views = torch.as_tensor(n_views).to(dt)

    # Translation in centimetres: L-BFGS is scale sensitive, and a centimetre moves the
    # surface about as much as a radian of orientation or a unit of PCA moves a fingertip.
    TRANSL_UNIT = 0.01
    x = np.concatenate([fp0[idx, :3].ravel(), np.zeros(B * n_pca), tr0[idx].ravel() / TRANSL_UNIT])

    def unpack(xt):
        go = xt[:3 * B].view(B, 3)
        dp = xt[3 * B:3 * B + n_pca * B].view(B, n_pca)
        tr = xt[3 * B + n_pca * B:].view(B, 3) * TRANSL_UNIT
        return go, dp, tr

    def forward(xt):
        go, dp, tr = unpack(xt)
        pose = torch.cat([go, art0 + dp @ comp], 1)
        o = layer(betas_t, pose, transl=tr)
        return o, dp

    scales = np.geomspace(scale_start_m or scale_m, scale_m, max(outer, 1))

    def frames_loss(o, C, rho, sil_w, collisions=None):
        """The data terms (B,) of every frame (torch, m^2): the per-frame means
        of the module docstring, all frames in one batch of tensor operations.
        `C` the correspondences of `correspond` (points (N, 3), their frame
        (N,), surface sample (N,), 1 / points of their frame (N,), the
        sample's unit normal (N, 3) when the correspondences were found: fixed
        within a round, as in point-to-plane ICP, which keeps the normals out
        of the backward pass)."""
        P, bp, J, w, n = C
        loss = torch.zeros(B, dtype=dt)
        if len(P):
            flat = bp * S + J
            d = P - samples(o.vertices).index_select(0, flat)
            rn = (d * n).sum(-1)
            loss = loss.index_add(0, bp, (rho(rn ** 2) + 0.05 * rho((d ** 2).sum(-1))) * w)
        if silhouette_weight > 0 and views is not None:
            out = views.outside_m(o.vertices[view_frame]) * sil_w[view_frame]  # (Vt, 778)
            per_view = rho(out ** 2).mean(-1)
            loss = loss + silhouette_weight * torch.zeros(B, dtype=dt).index_add(0, view_frame, per_view) \
                / n_views.clamp_min(1)
        if pad_weight > 0:
            loss = loss + pad_weight * rho(torch.relu(o.vertices[..., 2]) ** 2).mean(-1)
        if intersection_weight > 0 and collisions is not None and len(collisions):
            loss = loss + intersection_weight * mesh_intersection_loss(o.vertices, faces_t, collisions,
                                                                       intersection_sigma_mm)
        return loss

    def correspond(x, collide=True):
        with torch.no_grad():
            o, _ = forward(torch.as_tensor(x))
            samp = sample_surface(o.vertices, sid, sw_)  # (B, S, 3)
            nrm = sample_surface(o.normals, sid, sw_)
            nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        # Masks say nothing within `pad_band_m` of the pad (cleaned by the depth support there).
        sil_w = (o.vertices[..., 2] < -pad_band_m).to(dt)
        P, J = [], []
        for b, c in enumerate(clouds_b):
            j, okc = _correspond(samp[b].numpy(), nrm[b].numpy(), c)
            P.append(c.points[okc])
            J.append(j[okc])
        n = np.array([len(p) for p in P])
        bp = np.repeat(np.arange(B), n)
        Jc = np.concatenate(J)
        C = (torch.as_tensor(np.concatenate(P)).to(dt), torch.as_tensor(bp), torch.as_tensor(Jc),
             torch.as_tensor(1.0 / n[bp]).to(dt), nrm[torch.as_tensor(bp), torch.as_tensor(Jc)])
        col = None
        if intersection_weight > 0 and collide:
            t0 = time.perf_counter()
            col = detect_collisions(o.vertices, faces, part_filter)
            if timer is not None:
                timer.add("collisions", time.perf_counter() - t0)
        return o, samp.numpy(), P, J, C, sil_w, col

    def soft_l1(s):
        return lambda r2: 2 * s * s * (torch.sqrt(1 + r2 / (s * s)) - 1)  # of a squared residual, m^2

    for it in range(outer):
        rho = soft_l1(float(scales[it]))
        _, _, _, _, C, sil_w, col = correspond(x, collide=it >= outer - intersection_rounds)

        def loss_grad(xv):
            xt = torch.tensor(xv, requires_grad=True)
            o, dp = forward(xt)
            loss = (frames_loss(o, C, rho, sil_w, col).sum() + pca_prior * (dp ** 2).sum()) / B
            loss.backward()
            return float(loss.detach()), xt.grad.numpy().astype(np.float64)
        x = minimize(loss_grad, x, jac=True, method="L-BFGS-B",
                     options={"maxiter": int(iterations), "maxfun": int(maxfun_factor * iterations), "ftol": 1e-15,
                              "gtol": 1e-12}).x
    o, samp, P, J, C, sil_w, col = correspond(x)
    cost = np.full(T, np.inf)
    with torch.no_grad():
        go, dp, tr = unpack(torch.as_tensor(x))
        pose = torch.cat([go, art0 + dp @ comp], 1).numpy()
        per_frame = frames_loss(o, C, soft_l1(scale_m), sil_w, col).numpy()
    for b, t in enumerate(idx):
        # Unmatched points (no facing surface) count as misses, as in the rigid fit.
        cost[t] = float(per_frame[b]) * len(clouds_b[b]) / max(len(P[b]), 1)
        out_fp[t], out_tr[t] = pose[b], tr.numpy()[b]
        d = np.linalg.norm(P[b] - samp[b][J[b]], axis=1)
        d = d[d < 3 * scale_m]
        rms[t] = float(np.sqrt(np.mean(d ** 2))) if len(d) else np.nan
    return CloudFit(out_fp, out_tr, rms, ok, cost)

__all__ = ["CloudFit", "HandCloud", "RigidFit", "ViewEvidence", "fit_mano_to_clouds", "fit_rigid_to_points",
           "hand_cloud", "hand_points_world", "sample_surface", "surface_samples"]
