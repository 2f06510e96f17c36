"""Annotation-quality metrics (paper, supplementary "Losses by Stages").

- `hard_render_losses`: per (frame, view) the hard L_M = 1 - IoU(hard
  silhouette, mask > 0.5) and L_D (depth volumetric IoU loss) of a mesh in
  the hand-centred crops (`RenderObjective.evaluate_hard`); NaN at unusable views;
- `losses_by_stages`: the paper's table, mean over the (frame, view) pairs
  of the annotated frames, overall / with contact / without contact;
- `mpjpe_mm`, `v2v_mm`: per-frame mean keypoint / vertex distance, mm;
- `vertex_to_surface_mm`, `surface_distance_mm`: per-frame mean / per-point
  exact distance to the nearest point of a triangle surface, mm: the V2V
  of a session that rendered the fine hand (`V2V_DEFINITIONS`);
- `match_timeline`: the ground-truth pulse of every timeline frame;
- `qa_flags`: the flag bits of the `qa` layout.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from egopressure.fit.objective import RenderObjective
from egopressure.fit.observations import ObservationSource

STAGES = ("init", "pose", "shape")
"""The meshes the QA compares, in pipeline order (the table's Initial / Pose. / Pose. + Shape.)."""
TABLE_ROWS = ("overall", "with_contact", "without_contact")
GROUNDTRUTH_METRICS = ("mpjpe_mm", "tips_mm", "v2v_mm")
"""The errors against the simulator's ground truth (`SequenceGroundTruth.true_surface`, what was rendered),
per stage (`qa` layout): 21 keypoints and the 5 fingertip keypoints (the paper's "3D tips error"),
keypoint to keypoint (for the fine hand: its own joints, tips its nail-tip points); the 778 fitted
vertices, as `V2V_DEFINITIONS` says; mean over the frames, mm."""

FLAG_MASK = 1
"""The shape stage's hard L_M is above `max_mask_loss`."""
FLAG_DEPTH = 2
"""The shape stage's hard L_D is above `max_depth_loss`."""
FLAG_PRESSURE = 4
"""The pressure reprojection's contact IoU is below `min_pressure_contact_iou`."""
FLAG_NOT_ANNOTATED = 8
"""The shape stage did not annotate the frame."""
FLAG_GROUNDTRUTH = 16
"""The shape stage's MPJPE against the simulator's ground truth is above `max_mpjpe_mm`."""
FLAG_BITS = "1: L_M above max; 2: L_D above max; 4: pressure contact IoU below min; 8: not annotated; 16: MPJPE vs ground truth above max"


@torch.no_grad()
def hard_render_losses(objective: RenderObjective, source: ObservationSource, vertices: np.ndarray,
                       frames: np.ndarray, size: int, batch: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Hard L_M and L_D of `vertices` (T, 778, 3) world metres at the
    timeline frames `frames` (F,), crops of `size` pixels. Returns two
    (T, 7) float arrays, NaN at unusable views and frames not in `frames`
    or with non-finite vertices."""
    T = len(vertices)
    lm = np.full((T, 7), np.nan)
    ld = np.full((T, 7), np.nan)
    frames = np.asarray([t for t in frames if np.isfinite(vertices[t]).all()], dtype=np.int64)
    for i in range(0, len(frames), batch):
        fr = frames[i:i + batch]
        views = source.batch(fr, size)
        v = torch.as_tensor(vertices[fr], dtype=objective.dtype, device=objective.device)
        ev = objective.evaluate_hard(v, views)
        lm[fr], ld[fr] = ev["L_M"].cpu().double().numpy(), ev["L_D"].cpu().double().numpy()
    return lm, ld


def view_mean(x: np.ndarray) -> np.ndarray:
    """(T, V) -> (T,) mean over the finite views (NaN where none)."""
    n = np.isfinite(x).sum(1)
    return np.where(n > 0, np.nansum(x, 1) / np.maximum(n, 1), np.nan)


def losses_by_stages(per_view: dict[str, dict[str, np.ndarray]], annotated: np.ndarray,
                     contact: np.ndarray) -> dict:
    """The "Losses by Stages" table. per_view: {"L_D" / "L_M": {stage: (T, V)}};
    annotated, contact (T,) bool. Each cell is the mean over the finite
    (frame, view) pairs of the annotated frames in the row (the paper counts
    frames x 7 views); "n_frames" and "n_views" give the counts.
    Returns {metric: {row: {stage: value or None}}, "counts": {row: {...}}}."""
    rows = {"overall": annotated, "with_contact": annotated & contact, "without_contact": annotated & ~contact}
    out: dict = {}
    for metric, stages in per_view.items():
        out[metric] = {}
        for row, sel in rows.items():
            cell = {}
            for stage, x in stages.items():
                vals = x[sel]
                vals = vals[np.isfinite(vals)]
                cell[stage] = float(vals.mean()) if vals.size else None
            out[metric][row] = cell
    any_metric = next(iter(per_view.values()))
    ref = any_metric.get("shape", next(iter(any_metric.values())))
    out["counts"] = {row: {"n_frames": int(sel.sum()), "n_views": int(np.isfinite(ref[sel]).sum())}
                     for row, sel in rows.items()}
    return out


def mpjpe_mm(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Mean per-joint position error per frame, mm: pred, gt (T, J, 3) metres -> (T,) (NaN where either is missing)."""
    return np.linalg.norm(np.asarray(pred, float) - np.asarray(gt, float), axis=-1).mean(-1) * 1000.0


v2v_mm = mpjpe_mm
"""Mean vertex-to-vertex distance per frame, mm: (T, 778, 3) metres -> (T,) (vertex i against vertex i)."""

V2V_DEFINITIONS = {
    "fitter": "vertex-to-vertex: mean distance between corresponding vertices of the fitted and the true 778-vertex "
              "meshes (the rendered hand is the fitter's model)",
    "fine": "vertex-to-surface: mean distance from each fitted vertex to the nearest point of the rendered fine "
            "surface (egopressure.synth.fine_hand, exact point-to-triangle; no vertex correspondence exists)",
}
"""What `v2v_mm` measures, by the session's `hand_surface` (the ground truth's `SequenceGroundTruth.hand_surface`)."""


def triangle_grid(n_per_side: int = 4) -> np.ndarray:
    """Barycentric weights (S, 3) of a regular grid of points on a triangle
    (`n_per_side` + 1 per side, corners included)."""
    n = n_per_side
    b = [(i / n, j / n, 1 - (i + j) / n) for i in range(n + 1) for j in range(n + 1 - i)]
    return np.asarray(b, np.float64)


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points (..., 3) to points p (..., 3) on the triangles (a, b, c) (..., 3 each), exact
    (Ericson, "Real-Time Collision Detection", 5.1.5: the Voronoi region of a vertex, an edge or the face)."""
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def ratio(num, den):
        return num / np.where(np.abs(den) > 1e-300, den, 1.0)

    den = va + vb + vc
    out = a + ratio(vb, den)[..., None] * ab + ratio(vc, den)[..., None] * ac  # the face's interior
    # The regions in reverse priority: a later one overrides an earlier one where both hold (on their borders).
    regions = (
        ((va <= 0) & (d4 >= d3) & (d5 >= d6), b + ratio(d4 - d3, (d4 - d3) + (d5 - d6))[..., None] * (c - b)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ratio(d2, d2 - d6)[..., None] * ac),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ratio(d1, d1 - d3)[..., None] * ab),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    )
    for mask, q in regions:
        out = np.where(mask[..., None], q, out)
    return out


def _surface_anchors(tri: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Points on every triangle of tri (F, 3, 3): a barycentric grid of ceil(longest edge / spacing) steps
    per side. Returns (anchors (A, 3), the triangle of each (A,), cover m): every point of the surface lies
    within `cover` of an anchor of its own triangle (the longest edge of a grid cell)."""
    edge = np.linalg.norm(tri - tri[:, [1, 2, 0]], axis=2).max(axis=1)
    n = np.clip(np.ceil(edge / spacing_m), 1, 64).astype(np.int64)
    pts, owner = [], []
    for k in np.unique(n):
        sel = np.flatnonzero(n == k)
        pts.append(np.einsum("sk,fkc->fsc", triangle_grid(int(k)), tri[sel]).reshape(-1, 3))
        owner.append(np.repeat(sel, len(triangle_grid(int(k)))))
    return np.concatenate(pts), np.concatenate(owner), float((edge / n).max())


def _nearest_on(d: np.ndarray, p: np.ndarray, tri: np.ndarray, rows: np.ndarray, faces: np.ndarray) -> None:
    """d[rows] = min(d[rows], distance of p[rows] to the triangles tri[faces]) in place (m; pairs deduplicated)."""
    pair = np.unique(rows * len(tri) + faces)
    rows, faces = pair // len(tri), pair % len(tri)
    for a in range(0, len(rows), 1 << 17):  # bounded memory
        r, f = rows[a:a + (1 << 17)], faces[a:a + (1 << 17)]
        q = closest_points_on_triangles(p[r], tri[f, 0], tri[f, 1], tri[f, 2])
        np.minimum.at(d, r, np.linalg.norm(q - p[r], axis=-1))


def surface_distance_mm(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, spacing_m: float = 0.001,
                        candidates: int = 32) -> np.ndarray:
    """(N,) exact distance in mm from points (N, 3) m to the triangle mesh (vertices (V, 3) m, faces (F, 3)).

    The surface is sampled (`_surface_anchors`, about `spacing_m` apart, each
    sample knowing its triangle) into a KD-tree. A point is measured exactly
    (`closest_points_on_triangles`) against the triangles of its `candidates`
    nearest samples. That is its true distance d whenever d <= (distance to
    the farthest of those samples - the sampling's cover radius): every
    other triangle is then farther. Where this does not hold, the point is
    measured against the triangles of every sample within d + cover. Exact to
    rounding (tests/qa/test_fine_groundtruth.py checks it against every
    triangle); `trimesh.proximity.closest_point` was off by up to 0.03 mm on
    the fine hand and slower."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]  # (F, 3, 3)
    if len(tri) == 0:
        raise ValueError("surface_distance_mm: the mesh has no faces")
    if len(p) == 0:
        return np.zeros(0)
    if not np.isfinite(tri).all():
        raise ValueError("surface_distance_mm: the mesh has non-finite vertices")
    anchors, owner, cover = _surface_anchors(tri, spacing_m)
    tree = cKDTree(anchors)
    d = np.full(len(p), np.inf)
    todo = np.arange(len(p))
    for k in (candidates, 8 * candidates):  # the nearest samples' triangles; more samples where unsure
        k = min(k, len(anchors))
        da, ia = tree.query(p[todo], k)
        da, ia = da.reshape(len(todo), k), ia.reshape(len(todo), k)
        _nearest_on(d, p, tri, np.repeat(todo, k), owner[ia].ravel())
        todo = todo[d[todo] > da[:, -1] - cover] if k < len(anchors) else todo[:0]
        if not len(todo):
            break
    if len(todo):  # every triangle with a sample within the distance found + the cover
        balls = tree.query_ball_point(p[todo], d[todo] + cover)
        rows = np.repeat(todo, [len(x) for x in balls])
        _nearest_on(d, p, tri, rows, owner[np.concatenate([np.asarray(x, np.int64) for x in balls])])
    return 1000.0 * d


def vertex_to_surface_mm(meshes: list[np.ndarray], surface: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """Per frame, the mean distance in mm from the vertices of each mesh in
    `meshes` ((T, V, 3) metres each) to the nearest point of the triangle
    surface (T, Vs, 3) metres with `faces` (F, 3) (`surface_distance_mm`):
    one (T,) array per mesh, NaN where the mesh's or the surface's frame is
    not finite. The surface's samples are built once per frame for all meshes:
    measured on the fine hand (3876 vertices) with three 778-vertex meshes,
    about 0.3 s per frame on the shared, loaded 2-core machine (the QA stage
    of a 16-frame tiny sequence: 4.0 s against 1.6 s with index-matched V2V)."""
    T = len(surface)
    out = [np.full(T, np.nan) for _ in meshes]
    for m in meshes:
        if len(m) != T:
            raise ValueError(f"vertex_to_surface_mm: a mesh has {len(m)} frames, the surface {T}")
    for t in range(T):
        if not np.isfinite(surface[t]).all():
            continue
        ok = [i for i, m in enumerate(meshes) if np.isfinite(m[t]).all()]
        if not ok:
            continue
        d = surface_distance_mm(np.concatenate([meshes[i][t] for i in ok]), surface[t], faces)
        for i, part in zip(ok, np.split(d, np.cumsum([len(meshes[i][t]) for i in ok])[:-1])):
            out[i][t] = float(part.mean())
    return out


def match_timeline(timeline_us: np.ndarray, gt_us: np.ndarray, max_dt_us: int) -> np.ndarray:
    """(T,) index of the ground-truth pulse nearest in OS time to each timeline
    frame, -1 where none is within `max_dt_us`."""
    gt_us = np.asarray(gt_us, np.int64)
    order = np.argsort(gt_us)
    s = gt_us[order]
    i = np.clip(np.searchsorted(s, timeline_us), 1, max(len(s) - 1, 1))
    lo, hi = s[np.maximum(i - 1, 0)], s[np.minimum(i, len(s) - 1)]
    pick = np.where(np.abs(timeline_us - lo) <= np.abs(hi - timeline_us), i - 1, i)
    pick = np.clip(pick, 0, len(s) - 1)
    ok = np.abs(s[pick] - timeline_us) <= max_dt_us
    return np.where(ok, order[pick], -1)


def qa_flags(lm_shape: np.ndarray, ld_shape: np.ndarray, pressure_iou: np.ndarray, annotated: np.ndarray,
             mpjpe_shape: np.ndarray | None, cfg) -> np.ndarray:
    """(T,) uint8 flag bits (FLAG_*) from per-frame metrics (T,) and a `QaConfig`.
    NaN metrics raise no flag (no view, or no contact in either grid)."""
    with np.errstate(invalid="ignore"):
        f = np.zeros(len(annotated), np.uint8)
        f[annotated & (lm_shape > cfg.max_mask_loss)] |= FLAG_MASK
        f[annotated & (ld_shape > cfg.max_depth_loss)] |= FLAG_DEPTH
        f[annotated & (pressure_iou < cfg.min_pressure_contact_iou)] |= FLAG_PRESSURE
        f[~annotated] |= FLAG_NOT_ANNOTATED
        if mpjpe_shape is not None:
            f[annotated & (mpjpe_shape > cfg.max_mpjpe_mm)] |= FLAG_GROUNDTRUTH
    return f


__all__ = ["FLAG_BITS", "FLAG_DEPTH", "FLAG_GROUNDTRUTH", "FLAG_MASK", "FLAG_NOT_ANNOTATED", "FLAG_PRESSURE",
           "GROUNDTRUTH_METRICS", "STAGES", "TABLE_ROWS", "V2V_DEFINITIONS", "closest_points_on_triangles",
           "hard_render_losses", "losses_by_stages", "match_timeline", "mpjpe_mm", "qa_flags", "surface_distance_mm",
           "triangle_grid", "v2v_mm", "vertex_to_surface_mm", "view_mean"]
