"""Head tracking: the head-mounted camera's pose on every timeline frame.

Per frame of the head-mounted camera's IR stream: blob detection
(`blobs`), marker identification (`identify`), PnP with the reprojection-error
gate (`pose`); then untracked frames between tracked ones are filled by slerp
(`interpolate`).

Frames are tracked in blocks of consecutive frames (`PredictionConfig.block_frames`),
the blocks in parallel threads. Within a block, each frame first tries the previous
frame's pose: every marker is projected with it and takes its mutual nearest blob
(`predict_identification`). That labelling is kept only when it includes every marker
the previous frame used and its PnP pose passes the gate with each marker within
`verify_tolerance_px`. Otherwise the frame goes to the full identification, as does
each block's first frame, so the result does not depend on the number of threads.
On the synthetic test sequences this labels exactly what the full search labels.

`track_head` is the stage's algorithm on plain arrays; the store wiring
(`run_tracking`) sits on top of it.
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CameraCalibration
from egopressure.rig.markers import MarkerLayout
from egopressure.tracking.blobs import detect_blobs
from egopressure.tracking.config import TrackingConfig
from egopressure.tracking.identify import MarkerIdentification, identify_markers
from egopressure.tracking.interpolate import interpolate_poses
from egopressure.tracking.pose import PoseEstimate, estimate_pose, reprojection_errors_px


class TrackStatus(enum.IntEnum):
    """Per-frame status of the head pose (stored as uint8)."""

    TRACKED = 0
    """Pose from this frame's markers (PnP, reprojection error within the gate)."""
    INTERPOLATED = 1
    """No usable markers in this frame: pose by slerp between tracked frames."""
    LOST = 2
    """No pose: before the first / after the last tracked frame, or in a gap
    longer than `interpolation.max_gap_frames`; ego_R, ego_T are NaN."""


class FrameSource(Protocol):
    """What `track_head` reads IR frames from: an (N, H, W) array, an h5py
    dataset, or any object with len() and integer indexing to an (H, W) frame."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> np.ndarray: ...


@dataclass(frozen=True)
class HeadTrack:
    """The head-mounted camera's pose per timeline frame (T frames).

    - `ego_R` (T, 3, 3), `ego_T` (T, 3): world -> colour camera of the
      head-mounted device, metres, P_cam = R P_world + T (the release's
      ego_R, ego_T); NaN where `status` is LOST.
    - `reprojection_error_px` (T,): mean PnP reprojection error on the IR
      image, pixels; NaN where no PnP pose was computed.
    - `status` (T,) uint8: `TrackStatus`.
    - `n_markers` (T,) int16: identified markers (0 where none).
    - `frame_index` (T,) int64: the IR frame read for each timeline frame (-1: none).
    - `rejections`: why frames were not tracked, reason -> count.
    """

    ego_R: np.ndarray
    ego_T: np.ndarray
    reprojection_error_px: np.ndarray
    status: np.ndarray
    n_markers: np.ndarray
    frame_index: np.ndarray
    rejections: dict[str, int] = field(default_factory=dict)

    @property
    def tracked(self) -> np.ndarray:
        """(T,) bool."""
        return self.status == TrackStatus.TRACKED

    def summary(self) -> dict[str, float]:
        """Fractions per status and the mean reprojection error of tracked frames."""
        T = max(len(self.status), 1)
        err = self.reprojection_error_px[self.tracked]
        return {
            "frames": float(len(self.status)),
            "tracked_fraction": float(np.sum(self.status == TrackStatus.TRACKED) / T),
            "interpolated_fraction": float(np.sum(self.status == TrackStatus.INTERPOLATED) / T),
            "lost_fraction": float(np.sum(self.status == TrackStatus.LOST) / T),
            "mean_reprojection_error_px": float(err.mean()) if len(err) else float("nan"),
        }


def track_frame(ir: np.ndarray, layout: MarkerLayout, calibration: CameraCalibration,
                cfg: TrackingConfig | None = None, previous: PoseEstimate | None = None) -> PoseEstimate:
    """Blobs -> markers -> pose of one IR frame (H, W) of the head-mounted camera.

    With `previous` (the preceding frame's estimate, when it was tracked) the markers are first
    identified by its pose (`predict_identification`); the full identification runs when that
    gives no accepted pose."""
    cfg = cfg or TrackingConfig()
    blobs = detect_blobs(ir, cfg.blobs)
    if previous is not None and previous.ok and cfg.prediction.enabled:
        ident = predict_identification(blobs.centroids, layout, calibration, previous, cfg)
        if ident is not None:
            est = estimate_pose(ident, layout, calibration, cfg.pose)
            tol = cfg.identification.verify_tolerance_px
            if est.ok and _residuals_px(est, ident, layout, calibration).max() <= tol:
                return est
    ident = identify_markers(blobs.centroids, layout, calibration.depth, cfg.identification)
    return estimate_pose(ident, layout, calibration, cfg.pose)


def _residuals_px(est: PoseEstimate, ident: MarkerIdentification, layout: MarkerLayout,
                  calibration: CameraCalibration) -> np.ndarray:
    """(K,) distances (pixels) of the identified blobs from their markers projected with the pose."""
    rvec, _ = cv2.Rodrigues(np.asarray(est.R_depth, np.float64))
    return reprojection_errors_px(layout.positions[ident.marker_index], ident.points_px, rvec,
                                  np.asarray(est.T_depth, np.float64), calibration.depth)


def predict_identification(points_px: np.ndarray, layout: MarkerLayout, calibration: CameraCalibration,
                           previous: PoseEstimate, cfg: TrackingConfig) -> MarkerIdentification | None:
    """Label blobs (n, 2) distorted pixels by every marker projected with `previous`'s pose: a
    marker takes its mutual nearest blob within `cfg.prediction.tolerance_px`. None unless every
    marker `previous` identified finds its blob (a marker that vanished, or a new blob in its
    place, goes to the full search; markers that reappear join)."""
    P = np.asarray(points_px, np.float64).reshape(-1, 2)
    if len(P) < max(cfg.identification.min_markers, previous.n_markers):
        return None
    d = calibration.depth
    rvec, _ = cv2.Rodrigues(np.asarray(previous.R_depth, np.float64))
    uv, _ = cv2.projectPoints(layout.positions, rvec, np.asarray(previous.T_depth, np.float64), d.K, d.dist)
    dist = np.linalg.norm(uv.reshape(-1, 1, 2) - P[None], axis=2)  # (markers, blobs)
    blob = dist.argmin(1)
    mi = np.arange(len(layout))
    found = (dist.argmin(0)[blob] == mi) & (dist[mi, blob] <= cfg.prediction.tolerance_px)
    if not found[previous.marker_index].all() or found.sum() < cfg.identification.min_markers:
        return None
    mi = mi[found]
    return MarkerIdentification(ok=True, marker_index=mi, blob_index=blob[found], points_px=P[blob[found]],
                                ids=tuple(layout.ids[i] for i in mi), method="predicted")


def _reason_key(reason: str) -> str:
    """Group rejection messages by kind: their first two ':'-parts without numbers."""
    head = ":".join(reason.split(":")[:2])
    return " ".join("".join(c for c in head if not c.isdigit() and c not in ".=").split())


def track_head(ir_frames: FrameSource, calibration: CameraCalibration, layout: MarkerLayout,
               frame_index: Sequence[int] | np.ndarray | None = None, cfg: TrackingConfig | None = None,
               times_us: np.ndarray | None = None, progress: Progress = NULL_PROGRESS,
               workers: int = 1) -> HeadTrack:
    """The head-mounted camera's pose on every timeline frame.

    - `ir_frames`: the head-mounted camera's IR frames (N, H, W) (array or lazy
      `FrameSource`), at the depth sensor's resolution.
    - `calibration`: that device's calibration (`depth` intrinsics and
      distortion for PnP, `depth_to_color` for the colour pose).
    - `layout`: the IR markers.
    - `frame_index` (T,): for each timeline frame, the row of `ir_frames`
      (-1: the camera has no frame there, e.g. dropped); default every frame
      in order. Sync's `camera_frame[:, 0]`.
    - `times_us` (T,): timeline timestamps for the interpolation (default:
      uniform frames).
    - `workers`: threads tracking frames in parallel (OpenCV and most numpy
      kernels release the GIL); a runtime choice, results do not depend on it.

    Returns a `HeadTrack` with one entry per timeline frame.
    """
    cfg = cfg or TrackingConfig()
    n_src = len(ir_frames)
    fi = np.arange(n_src, dtype=np.int64) if frame_index is None else np.asarray(frame_index, dtype=np.int64)
    if fi.ndim != 1:
        raise ValueError(f"frame_index must be (T,), got shape {fi.shape}")
    if np.any(fi >= n_src):
        raise ValueError(f"camera {calibration.token!r}: frame_index refers to frame {int(fi.max())} "
                         f"but the IR stream has {n_src} frames")
    T = len(fi)
    R = np.full((T, 3, 3), np.nan)
    Tr = np.full((T, 3), np.nan)
    err = np.full(T, np.nan)
    n_markers = np.zeros(T, dtype=np.int16)
    tracked = np.zeros(T, dtype=bool)
    reasons: Counter[str] = Counter()
    todo = np.nonzero(fi >= 0)[0]
    reasons["no IR frame"] = int(T - len(todo))

    def block(js: np.ndarray) -> list[PoseEstimate]:
        """Consecutive timeline frames, in order: each frame predicted from the one before
        (`PredictionConfig`), the block's first by the full search."""
        out, prev = [], None
        for j in js:
            est = track_frame(np.asarray(ir_frames[int(fi[j])]), layout, calibration, cfg, prev)
            out.append(est)
            prev = est if est.ok else None
        return out

    bsize = cfg.prediction.block_frames
    blocks = [todo[i:i + bsize] for i in range(0, len(todo), bsize)]
    per_round = max(len(blocks) // 20, 1) * max(workers, 1)
    done = 0
    with ThreadPoolExecutor(max_workers=max(workers, 1)) as pool:
        for start in range(0, len(blocks), per_round):
            bs = blocks[start:start + per_round]
            results = list(pool.map(block, bs)) if workers > 1 else [block(b) for b in bs]
            js = np.concatenate(bs)
            ests = [e for r in results for e in r]
            done += len(js)
            for j, est in zip(js, ests):
                n_markers[j] = est.n_markers
                err[j] = est.reprojection_error_px
                if est.ok:
                    R[j], Tr[j], tracked[j] = est.R, est.T, True
                else:
                    reasons[_reason_key(est.reason)] += 1
            progress.advance("frames", done, len(todo))
    if not reasons["no IR frame"]:
        del reasons["no IR frame"]
    status = np.full(T, TrackStatus.LOST, dtype=np.uint8)
    status[tracked] = TrackStatus.TRACKED
    if cfg.interpolation.enabled:
        R, Tr, filled = interpolate_poses(R, Tr, tracked, times_us, cfg.interpolation.max_gap_frames)
        status[filled] = TrackStatus.INTERPOLATED
    lost = status == TrackStatus.LOST
    R[lost], Tr[lost] = np.nan, np.nan
    track = HeadTrack(R, Tr, err, status, n_markers, fi, dict(reasons))
    for k, v in track.summary().items():
        progress.metric(k, v)
    return track
