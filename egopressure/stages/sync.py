"""The sync stage on the store: ingest -> `sync.h5` (docs/store-layout.md)."""

from __future__ import annotations

import json

import numpy as np

from egopressure.io.ingest import IngestedSequence
from egopressure.io.store import SequenceStore, StageWriter, write_array
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.stages.contract import StageDef, StageRef, StageResult
from egopressure.sync.config import SyncConfig
from egopressure.sync.synchronize import CameraStream, PadStream, synchronize

STAGE = StageDef("sync", code=__name__, version="1")


def run_sync(store: SequenceStore, ingest: StageRef, cfg: SyncConfig, progress: Progress = NULL_PROGRESS,
             workers: int = 2) -> StageResult:
    """Align every camera and the pad on the 30 Hz timeline of the marker log."""

    def compute(out: StageWriter) -> None:
        with IngestedSequence(ingest.path) as ing:
            calib, timing = ing.calibration, ing.timing
            cameras = {
                t: CameraStream(t, ing.device_timestamps(t), ing.h5[f"cameras/{t}/ir"], calib[t],
                                timing.exposure_delay_us[t])
                for t in CAMERA_TOKENS
            }
            pad = PadStream(ing.pressure_timestamps(), ing.h5["pressure/force"], timing.pad_sensor_delay_us)
            res = synchronize(cameras, pad, ing.marker_log, ing.markers, cfg, progress, workers=workers)
        f = out.h5
        tl = f.create_group("timeline")
        tl.create_dataset("os_timestamp_us", data=res.timestamps_us)
        tl.create_dataset("trigger_index", data=res.trigger_index)
        tl.create_dataset("camera_frame", data=res.camera_frame)
        tl.create_dataset("camera_timestamp_us", data=res.camera_timestamps_us)
        p = f.create_group("pressure")
        valid = ~np.isnan(res.pressure_counts).any(axis=(1, 2))
        write_array(p, "force_counts", res.pressure_counts.astype(np.float32), chunk_frames=8)
        write_array(p, "kpa", res.pressure_kpa.astype(np.float32), chunk_frames=8)
        p.create_dataset("valid", data=valid)
        p.create_dataset("pad_frame", data=res.pad_frame)
        p.create_dataset("pad_weight", data=res.pad_weight)
        report = res.report.to_json()
        f.attrs["report_json"] = json.dumps(report)
        out.metrics["timeline_frames"] = len(res)
        out.metrics["max_tick_residual_us"] = res.report.max_tick_residual_us
        out.metrics["frames_without_pressure"] = int((~valid).sum())
        for cam in res.report.cameras:
            out.metrics[f"dropped_{cam.token}"] = cam.dropped_frames
            out.metrics[f"frames_between_markers_{cam.token}"] = cam.frames_between_markers
        out.summary["report"] = report

    return STAGE.run(store, {"ingest": ingest}, cfg, compute)
