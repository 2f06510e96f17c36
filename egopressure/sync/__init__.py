"""Sync: marker-based clock alignment of every camera and the pressure pad
on one 30 Hz OS-time timeline (paper, supplementary "Details about Devices'
Synchronization in Dataset Acquisition").

Entry point: `synchronize(cameras, pad, marker_log, layout, cfg) -> SyncResult`.
"""

from egopressure.sync.clock import ClockMapping, map_camera_clock
from egopressure.sync.config import SyncConfig
from egopressure.sync.pressure import PadSelection, resample_pressure, select_pad_frames
from egopressure.sync.signal import (MarkerSwitching, SyncError, camera_light_signal, detect_switching,
                                     marker_projections, otsu_split)
from egopressure.sync.synchronize import (CameraStream, CameraSyncReport, PadStream, SyncReport, SyncResult,
                                          synchronize)

__all__ = [
    "CameraStream", "CameraSyncReport", "ClockMapping", "MarkerSwitching", "PadSelection", "PadStream",
    "SyncConfig", "SyncError", "SyncReport", "SyncResult", "camera_light_signal", "detect_switching",
    "map_camera_clock", "marker_projections", "otsu_split", "resample_pressure", "select_pad_frames",
    "synchronize",
]
