"""Annotation-quality metrics (paper, supplementary "Losses by Stages").

- `hard_render_losses`: per (frame, view) the hard L_M = 1 - IoU(hard
  silhouette, mask > 0.5) and L_D (depth volumetric IoU loss) of a mesh in
  the hand-centred crops (`RenderObjective.evaluate_hard`); NaN at unusable views;
- `losses_by_stages`: the paper's table, mean over the (frame, view) pairs
  of the annotated frames, overall / with contact / without contact;
- `mpjpe_mm`, `v2v_mm`: per-frame mean keypoint / vertex distance, mm;
- `match_timeline`: the ground-truth pulse of every timeline frame;
- `qa_flags`: the flag bits of the `qa` layout.
"""

from __future__ import annotations

import numpy as np
import torch

from egopressure.fit.objective import RenderObjective
from egopressure.fit.observations import ObservationSource

STAGES = ("init", "pose", "shape")
"""The meshes the QA compares, in pipeline order (the table's Initial / Pose. / Pose. + Shape.)."""
TABLE_ROWS = ("overall", "with_contact", "without_contact")
GROUNDTRUTH_METRICS = ("mpjpe_mm", "tips_mm", "v2v_mm")
"""The errors against the simulator's ground truth, per stage (`qa` layout): 21 keypoints, the 5
fingertip keypoints (the paper's "3D tips error"), 778 vertices; mean over the frames, mm."""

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
"""Mean vertex-to-vertex distance per frame, mm: (T, 778, 3) metres -> (T,)."""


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
           "GROUNDTRUTH_METRICS", "STAGES", "TABLE_ROWS", "hard_render_losses", "losses_by_stages", "match_timeline",
           "mpjpe_mm", "qa_flags", "v2v_mm", "view_mean"]
