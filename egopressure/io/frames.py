"""Synchronised frames of one sequence: what the per-frame stages (init,
fitting, QA, export, learning) read.

`SequenceFrames` joins the `ingest` stage (images, calibration), the `sync`
stage (the 30 Hz timeline: per timeline frame, which file of each camera and
the pressure grid) and, optionally, `tracking` (the head-mounted camera's
pose per timeline frame). Timeline frame t, camera token c:

    frames.color(t, c)          (H, W, 3) uint8 BGR, or None if c dropped it
    frames.depth(t, c)          (Hd, Wd) uint16 mm in the depth sensor frame, or None
    frames.depth_in_color(t, c) (H, W) float32 colour-camera z in metres (0 = none)
    frames.pose(t, c)           world -> colour (R (3, 3), T (3,)) metres
    frames.pressure_kpa(t)      (105, 185) float32 kPa
"""

from __future__ import annotations

from functools import cached_property

import h5py
import numpy as np

from egopressure.io.ingest import IngestedSequence
from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN, RigCalibration
from egopressure.rig.registration import depth_pixel_rays, register_depth_to_color
from egopressure.stages.contract import StageRef

TRACK_TRACKED, TRACK_INTERPOLATED, TRACK_LOST = 0, 1, 2


class SequenceFrames:
    """Read access to a sequence's synchronised frames (see module docstring).
    Keeps the stage files open; use as a context manager or call `close()`."""

    def __init__(self, ingest: StageRef, sync: StageRef, tracking: StageRef | None = None):
        self.refs = {"ingest": ingest, "sync": sync, "tracking": tracking}
        self.ingest = IngestedSequence(ingest.path)
        self._sync = h5py.File(sync.path, "r")
        self._track = h5py.File(tracking.path, "r") if tracking is not None else None
        self.camera_frame = self._sync["timeline/camera_frame"][()]
        """(T, 8) int64 file index per camera (CAMERA_TOKENS order), -1 = missing."""
        self.os_timestamp_us = self._sync["timeline/os_timestamp_us"][()]
        """(T,) int64 OS time of each timeline frame."""
        self._rays: dict[str, np.ndarray] = {}

    def close(self) -> None:
        self.ingest.close()
        self._sync.close()
        if self._track is not None:
            self._track.close()

    def __enter__(self) -> "SequenceFrames":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self.os_timestamp_us)

    @property
    def calibration(self) -> RigCalibration:
        return self.ingest.calibration

    @property
    def meta(self):
        return self.ingest.meta

    def file_index(self, t: int, token: str) -> int:
        return int(self.camera_frame[t, CAMERA_TOKENS.index(token)])

    def has(self, t: int, token: str) -> bool:
        return self.file_index(t, token) >= 0

    def color(self, t: int, token: str) -> np.ndarray | None:
        i = self.file_index(t, token)
        return None if i < 0 else self.ingest.color(token, i)

    def color_jpeg(self, t: int, token: str) -> bytes | None:
        i = self.file_index(t, token)
        return None if i < 0 else self.ingest.color_jpeg(token, i)

    def depth(self, t: int, token: str) -> np.ndarray | None:
        i = self.file_index(t, token)
        return None if i < 0 else self.ingest.depth(token, i)

    def ir(self, t: int, token: str) -> np.ndarray | None:
        i = self.file_index(t, token)
        return None if i < 0 else self.ingest.ir(token, i)

    def depth_in_color(self, t: int, token: str) -> np.ndarray | None:
        """Measured depth registered to the colour view, (H, W) float32 metres, 0 = none."""
        d = self.depth(t, token)
        if d is None:
            return None
        calib = self.calibration[token]
        if token not in self._rays:
            self._rays[token] = depth_pixel_rays(calib.depth)
        return register_depth_to_color(d, calib, self._rays[token])

    @cached_property
    def ego_R(self) -> np.ndarray:
        """(T, 3, 3) world -> ego colour rotation (NaN where lost)."""
        return self._tracking("ego_R")

    @cached_property
    def ego_T(self) -> np.ndarray:
        """(T, 3) world -> ego colour translation, metres (NaN where lost)."""
        return self._tracking("ego_T")

    @cached_property
    def ego_status(self) -> np.ndarray:
        """(T,) uint8: 0 tracked, 1 interpolated, 2 lost."""
        return self._tracking("status")

    def _tracking(self, name: str) -> np.ndarray:
        if self._track is None:
            raise ValueError("head-mounted camera poses need the tracking stage (none given)")
        return self._track[name][()]

    def pose(self, t: int, token: str) -> tuple[np.ndarray, np.ndarray]:
        """World -> colour camera (R (3, 3), T (3,)) at timeline frame t."""
        if token == EGO_TOKEN:
            return self.ego_R[t], self.ego_T[t]
        cam = self.calibration[token]
        return cam.R, cam.T

    def pressure_kpa(self, t: int | slice | None = None) -> np.ndarray:
        """(105, 185) float32 kPa at frame t, or (T, 105, 185) for all frames."""
        ds = self._sync["pressure/kpa"]
        return ds[()] if t is None else ds[t]

    def pressure_counts(self, t: int | slice | None = None) -> np.ndarray:
        ds = self._sync["pressure/force_counts"]
        return ds[()] if t is None else ds[t]
