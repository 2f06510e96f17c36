"""Triangulation of manually clicked nail tips (paper, supplementary
"Manual Annotation and Inspection").

Each tip (frame, finger) clicked in at least 2 views is triangulated (DLT on
undistorted pixels, `egopressure.init.triangulation`) over the largest subset
of its views whose reprojection errors are all within `max_reprojection_px`
(2 px, as the paper); a tip without 2 such views is dropped. The kept 3D tips
are the reference of `egopressure.qa.manual`.

- `triangulate_clicks(clicks, frames)` -> `TriangulatedTips` (one sequence);
- `consistent_subset(P, uv)`: the largest consistent subset of one tip's views.

Units: pixels of the stored colour image (clicks: distorted; residuals:
undistorted), world metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from egopressure.qa.clicks import ManualClicks, raise_click_error
from egopressure.rig.camera import EGO_TOKEN, undistort_pixels

MAX_REPROJECTION_PX = 2.0
"""The paper's threshold on the re-projection error of a triangulated manual tip, pixels."""


@dataclass(frozen=True)
class TriangulatedTips:
    """The N tips (frame, finger) of one sequence clicked in at least one view.

    frame (N,) int64; finger (N,) int64 (FINGERS index); point (N, 3) world
    metres (NaN where dropped); n_clicked (N,) views with a click (several
    annotators of one view are averaged first); n_used (N,) views kept;
    max_residual_px (N,) largest reprojection error of the kept views
    (undistorted pixels; NaN where not triangulated); kept (N,) bool;
    reason (N,) str: "" kept, "single view", "reprojection"."""

    frame: np.ndarray
    finger: np.ndarray
    point: np.ndarray
    n_clicked: np.ndarray
    n_used: np.ndarray
    max_residual_px: np.ndarray
    kept: np.ndarray
    reason: np.ndarray
    views_skipped: int = 0
    """Clicks on a camera without a pose at that frame (the head-mounted camera without tracking)."""

    def __len__(self) -> int:
        return len(self.frame)


@dataclass
class _Views:
    """Per-camera projection for one sequence: P (3, 4) per (frame, token), intrinsics per token."""

    frames: object
    ego: bool
    _cache: dict = field(default_factory=dict)

    def camera(self, t: int, token: str):
        """(intr, R, T) or None if the camera has no pose / image at frame t."""
        fr = self.frames
        if not fr.has(t, token):
            return None
        intr = fr.calibration[token].color
        if token == EGO_TOKEN:
            if not self.ego:
                return None
            R, T = fr.pose(t, token)
            if not (np.all(np.isfinite(R)) and np.all(np.isfinite(T))):
                return None
        else:
            R, T = fr.calibration[token].R, fr.calibration[token].T
        return intr, np.asarray(R, np.float64), np.asarray(T, np.float64)


def consistent_subset(P: np.ndarray, uv: np.ndarray, max_residual_px: float = MAX_REPROJECTION_PX,
                      min_views: int = 2) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The largest subset of V views whose DLT point reprojects within
    `max_residual_px` in each of them (ties: the smallest largest residual).

    P (V, 3, 4) projection matrices, uv (V, 2) undistorted pixels. Returns
    (X (3,) world metres, used (V,) bool, residual_px (V,) of every view to X),
    or (NaN (3,), None, residuals of the all-view DLT) if no subset of
    `min_views` views is consistent. Exhaustive (V <= 8 cameras: at most 247
    subsets): rejecting the worst view first can drop a good view, because
    one bad click drags the DLT point towards itself and the residual of
    another view grows larger than its own."""
    from itertools import combinations

    from egopressure.init.triangulation import project, triangulate_dlt

    V = len(P)

    def fit(idx):
        w = np.zeros(V)
        w[list(idx)] = 1.0
        X = triangulate_dlt(P, uv, w)
        if not np.all(np.isfinite(X)):
            return X, np.full(V, np.inf)
        depth = np.concatenate([X, [1.0]]) @ P[:, 2, :].T
        r = np.linalg.norm(project(P, X) - uv, axis=-1)
        return X, np.where(depth > 0, r, np.inf)

    for size in range(V, min_views - 1, -1):
        best = None
        for idx in combinations(range(V), size):
            X, r = fit(idx)
            worst = r[list(idx)].max()
            if worst <= max_residual_px and (best is None or worst < best[0]):
                best = (worst, X, idx, r)
        if best is not None:
            used = np.zeros(V, bool)
            used[list(best[2])] = True
            return best[1], used, best[3]
    X, r = fit(range(V))
    return np.full(3, np.nan), None, r


def triangulate_clicks(clicks: ManualClicks, frames, *, max_reprojection_px: float = MAX_REPROJECTION_PX,
                       min_views: int = 2, use_ego: bool | None = None) -> TriangulatedTips:
    """Triangulate the clicked tips of one sequence.

    `clicks`: the sequence's clicks (ManualClicks.for_sequence); `frames`: its
    `egopressure.io.frames.SequenceFrames` (calibration, which camera has an
    image at each timeline frame, and with tracking the head-mounted
    camera's poses). Clicks are undistorted with the colour intrinsics and
    the tip is the DLT over the largest subset of its views (at least
    `min_views`) whose reprojection errors are all within
    `max_reprojection_px` (`consistent_subset`). `use_ego`: include clicks on the
    head-mounted camera (default: when `frames` has tracking).
    Raises ClickFileError for a click at a frame outside the timeline, on a
    camera that has no image at that frame, or outside the image."""
    from egopressure.init.triangulation import projection_matrix

    if len(set(clicks.sequence.tolist())) > 1:
        raise ValueError(f"triangulate_clicks: clicks of one sequence expected, got {clicks.sequences}")
    if use_ego is None:
        use_ego = frames.refs.get("tracking") is not None
    views = _Views(frames, bool(use_ego))
    T = len(frames)
    groups: dict[tuple[int, int], dict[str, list[int]]] = {}
    skipped = 0
    for i in range(len(clicks)):
        t, tok = int(clicks.frame[i]), str(clicks.camera[i])
        if t >= T:
            raise_click_error(clicks.source, int(clicks.line[i]),
                              f"field 'frame': {t} is outside the sequence's timeline (0..{T - 1})")
        if not frames.has(t, tok):
            raise_click_error(clicks.source, int(clicks.line[i]),
                              f"field 'camera': camera {tok} has no image at frame {t}")
        intr = frames.calibration[tok].color
        u, v = clicks.uv[i]
        if u > intr.width - 0.5 or v > intr.height - 0.5:
            raise_click_error(clicks.source, int(clicks.line[i]),
                              f"field {'u' if u > intr.width - 0.5 else 'v'!r}: ({u:g}, {v:g}) is outside "
                              f"camera {tok}'s {intr.width} x {intr.height} image")
        if views.camera(t, tok) is None:
            skipped += 1
            continue
        groups.setdefault((t, int(clicks.finger[i])), {}).setdefault(tok, []).append(i)
    keys = sorted(groups)
    N = len(keys)
    point = np.full((N, 3), np.nan)
    n_clicked = np.zeros(N, np.int64)
    n_used = np.zeros(N, np.int64)
    max_res = np.full(N, np.nan)
    reason = np.full(N, "", dtype=object)
    for n, (t, fi) in enumerate(keys):
        per_view = groups[(t, fi)]
        n_clicked[n] = len(per_view)
        if len(per_view) < min_views:
            reason[n] = "single view"
            continue
        P, uv = [], []
        for tok, idx in sorted(per_view.items()):
            intr, R, Tv = views.camera(t, tok)
            # several annotators of one view: their mean click
            uv.append(undistort_pixels(clicks.uv[idx].mean(0, keepdims=True), intr)[0])
            P.append(projection_matrix(intr.K, R, Tv))
        X, used, res = consistent_subset(np.asarray(P), np.asarray(uv), max_reprojection_px, min_views)
        if used is not None:
            point[n] = X
            n_used[n] = int(used.sum())
            max_res[n] = float(res[used].max())
        else:
            reason[n] = "reprojection"
    kept = reason == ""
    return TriangulatedTips(np.asarray([k[0] for k in keys], np.int64), np.asarray([k[1] for k in keys], np.int64),
                            point, n_clicked, n_used, max_res, kept.astype(bool), reason, skipped)


__all__ = ["MAX_REPROJECTION_PX", "TriangulatedTips", "consistent_subset", "triangulate_clicks"]
