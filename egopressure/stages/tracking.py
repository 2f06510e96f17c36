"""The head-tracking stage on the store: ingest + sync -> `tracking.h5`
(docs/store-layout.md)."""

from __future__ import annotations

import h5py
import numpy as np

from egopressure.io.ingest import IngestedSequence
from egopressure.io.store import SequenceStore, StageWriter
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN
from egopressure.stages.contract import StageDef, StageRef, StageResult
from egopressure.tracking.config import TrackingConfig
from egopressure.tracking.track import TrackStatus, track_head

STAGE = StageDef("tracking", code=__name__, version="1")


def run_tracking(store: SequenceStore, ingest: StageRef, sync: StageRef, cfg: TrackingConfig,
                 progress: Progress = NULL_PROGRESS, workers: int = 2) -> StageResult:
    """The head-mounted camera's pose on every timeline frame."""

    def compute(out: StageWriter) -> None:
        with IngestedSequence(ingest.path) as ing, h5py.File(sync.path, "r") as s:
            frame_index = s["timeline/camera_frame"][:, CAMERA_TOKENS.index(EGO_TOKEN)]
            times = s["timeline/os_timestamp_us"][()]
            track = track_head(ing.h5[f"cameras/{EGO_TOKEN}/ir"], ing.calibration[EGO_TOKEN], ing.markers,
                               frame_index, cfg, times_us=times, progress=progress, workers=workers)
        f = out.h5
        f.create_dataset("ego_R", data=track.ego_R)
        f.create_dataset("ego_T", data=track.ego_T)
        f.create_dataset("reprojection_error_px", data=track.reprojection_error_px.astype(np.float32))
        f.create_dataset("status", data=track.status.astype(np.uint8))
        f.create_dataset("n_markers", data=track.n_markers.astype(np.int16))
        status = track.status
        tracked = status == TrackStatus.TRACKED
        out.metrics["tracked_share"] = float(tracked.mean()) if len(status) else 0.0
        out.metrics["interpolated_frames"] = int((status == TrackStatus.INTERPOLATED).sum())
        out.metrics["lost_frames"] = int((status == TrackStatus.LOST).sum())
        if tracked.any():
            out.metrics["mean_reprojection_error_px"] = float(np.nanmean(track.reprojection_error_px[tracked]))
        out.summary["rejections"] = {str(k): int(v) for k, v in track.rejections.items()}

    return STAGE.run(store, {"ingest": ingest, "sync": sync}, cfg, compute)
