"""Ingest stage: one raw sequence -> the store's `ingest` file.

Every image is decoded once to validate it (an unreadable or truncated file
fails the stage, naming the file); colour frames are stored as their original
JPEG bytes, depth and IR as chunked, compressed uint16 arrays. Decoding runs on
a thread pool (OpenCV releases the GIL), so both cores work. A dropped frame
(a gap of two or more trigger periods in a camera's device clock) is recorded,
not an error.

Layout of `ingest.h5`:

```
attrs: session, sequence_json, calibration_json, k4a_json, markers_json,
       timing_json, marker_log_json
cameras/<c>/device_timestamp_us   (N,) int64
cameras/<c>/color                 (N,) vlen uint8, JPEG bytes
cameras/<c>/depth                 (N, Hd, Wd) uint16 mm, chunk = 1 frame
cameras/<c>/ir                    (N, Hd, Wd) uint16
cameras/<c>  attrs: n_frames, n_dropped, dropped_before (frames after a gap),
                    color_size [H, W], depth_size [H, W]
pressure/force                    (M, 105, 185) float32 counts
pressure/os_timestamp_us          (M,) int64
```
"""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import h5py
import numpy as np

from egopressure.configbase import ConfigBase
from egopressure.io.raw import RawSequence, RawSession, RawSessionError, SequenceMeta, MarkerLog
from egopressure.io.store import SequenceStore, StageWriter, read_bytes, write_array, write_bytes_list
from egopressure.pipeline import RawRef, StageDef, StageResult
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CAMERA_TOKENS, RigCalibration
from egopressure.rig.timing import RigTiming

STAGE = StageDef("ingest", code=__name__, version="1")


class IngestConfig(ConfigBase):
    """Ingest: raw session -> store."""

    workers: int = 2
    """Threads decoding images in parallel (validation)."""
    compression: str = "lzf"
    """HDF5 filter for depth and IR frames: 'lzf' (fast) or 'gzip'."""
    gap_factor: float = 1.5
    """A device-clock step above gap_factor x trigger period marks dropped frames."""


def raw_ref(session: RawSession, sequence: str) -> RawRef:
    """The ingest stage's upstream: a raw sequence, keyed by its content."""
    return RawRef("raw-sequence", str(session.sequences[sequence].dir), session.sequence_key(sequence), sequence)


def run_ingest(store: SequenceStore, raw: RawRef, cfg: IngestConfig, session: RawSession | None = None,
               progress: Progress = NULL_PROGRESS) -> StageResult:
    """Ingest the raw sequence `raw` into `store` (see the module docstring)."""
    if session is None:
        from egopressure.io.raw import read_raw_session

        session = read_raw_session(Path(raw.path).parent)
    seq = session.sequences[raw.sequence]

    def compute(out: StageWriter) -> None:
        _ingest(session, seq, cfg, out, progress)

    return STAGE.run(store, {"raw": raw}, cfg, compute)


def _decode(path: Path, flags: int, kind: str) -> np.ndarray:
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise RawSessionError(f"{path}: cannot read {kind} frame ({exc.strerror})") from None
    img = cv2.imdecode(data, flags) if len(data) else None
    if img is None:
        raise RawSessionError(f"{path}: unreadable or truncated {kind} image")
    return img


def _read_color(path: Path) -> tuple[bytes, tuple[int, int]]:
    raw = path.read_bytes()
    img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR) if raw else None
    # A truncated JPEG still decodes (grey fill) with a warning: require the EOI marker too.
    if img is None or not raw.rstrip(b"\0").endswith(b"\xff\xd9"):
        raise RawSessionError(f"{path}: unreadable or truncated colour image")
    return raw, img.shape[:2]


def _ingest(session: RawSession, seq: RawSequence, cfg: IngestConfig, out: StageWriter, progress: Progress) -> None:
    t_start = time.perf_counter()
    f = out.h5
    f.attrs["session"] = session.session_id
    f.attrs["sequence_json"] = json.dumps({"name": seq.name, **seq.meta.to_json()})
    f.attrs["calibration_json"] = json.dumps(session.calibration.to_release_json())
    f.attrs["k4a_json"] = json.dumps({t: session.calibration[t].to_k4a_json() for t in CAMERA_TOKENS})
    f.attrs["markers_json"] = json.dumps(session.markers_json)
    f.attrs["timing_json"] = json.dumps(session.timing.to_json())
    f.attrs["marker_log_json"] = json.dumps(seq.marker_log.to_json())
    period = session.timing.trigger_period_us
    total_bytes = 0
    n_total = sum(c.n_frames for c in seq.cameras.values())
    done = 0
    with ThreadPoolExecutor(max(1, cfg.workers)) as pool:
        for token in CAMERA_TOKENS:
            cam = seq.cameras[token]
            calib = session.calibration[token]
            g = f.create_group(f"cameras/{token}")
            g.create_dataset("device_timestamp_us", data=cam.device_timestamp_us)
            colors = list(pool.map(_read_color, [cam.path("color", i) for i in cam.frame]))
            for (_, size), i in zip(colors, cam.frame):
                if size != (calib.color.height, calib.color.width):
                    raise RawSessionError(f"{cam.path('color', i)}: colour frame is {size[1]}x{size[0]}, "
                                          f"calibration says {calib.color.width}x{calib.color.height}")
            write_bytes_list(g, "color", [c[0] for c in colors])
            total_bytes += sum(len(c[0]) for c in colors)
            for stream in ("depth", "ir"):
                paths = [cam.path(stream, i) for i in cam.frame]
                frames = list(pool.map(lambda p: _decode(p, cv2.IMREAD_UNCHANGED, stream), paths))
                want = (calib.depth.height, calib.depth.width)
                for img, p in zip(frames, paths):
                    if img.dtype != np.uint16 or img.shape != want:
                        raise RawSessionError(f"{p}: {stream} frame must be uint16 {want[1]}x{want[0]}, "
                                              f"got {img.dtype} {img.shape[1] if img.ndim > 1 else '?'}x{img.shape[0]}")
                write_array(g, stream, np.stack(frames), chunk_frames=1, compression=cfg.compression)
                total_bytes += sum(os.path.getsize(p) for p in paths)
            steps = np.diff(cam.device_timestamp_us)
            gaps = np.flatnonzero(steps > cfg.gap_factor * period)
            n_dropped = int(np.sum(np.round(steps[gaps] / period) - 1)) if len(gaps) else 0
            g.attrs["n_frames"] = cam.n_frames
            g.attrs["n_dropped"] = n_dropped
            g.attrs["dropped_before"] = (gaps + 1).astype(np.int64)
            g.attrs["color_size"] = [calib.color.height, calib.color.width]
            g.attrs["depth_size"] = [calib.depth.height, calib.depth.width]
            out.metrics[f"frames_{token}"] = cam.n_frames
            out.metrics[f"dropped_{token}"] = n_dropped
            done += cam.n_frames
            progress.advance("ingest frames", done, n_total)
    force = seq.load_force()
    p = f.create_group("pressure")
    write_array(p, "force", force, chunk_frames=8, compression=cfg.compression)
    p.create_dataset("os_timestamp_us", data=seq.pressure_timestamp_us)
    total_bytes += os.path.getsize(seq.pressure_path)
    elapsed = time.perf_counter() - t_start
    out.metrics["pad_frames"] = len(force)
    out.metrics["raw_mb"] = total_bytes / 1e6
    out.metrics["mb_per_s"] = total_bytes / 1e6 / max(elapsed, 1e-9)
    out.summary["dropped"] = {t: int(out.metrics[f"dropped_{t}"]) for t in CAMERA_TOKENS}


@dataclass
class IngestedSequence:
    """Read access to an `ingest` stage file (open for the object's lifetime;
    use as a context manager or call `close()`)."""

    path: Path

    def __post_init__(self) -> None:
        self.h5 = h5py.File(self.path, "r")

    @staticmethod
    def open(store: SequenceStore) -> "IngestedSequence":
        store.info("ingest")
        return IngestedSequence(store.stage_path("ingest"))

    def close(self) -> None:
        self.h5.close()

    def __enter__(self) -> "IngestedSequence":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @cached_property
    def meta(self) -> SequenceMeta:
        d = json.loads(self.h5.attrs["sequence_json"])
        return SequenceMeta.from_json(d.pop("name"), d)

    @cached_property
    def calibration(self) -> RigCalibration:
        return RigCalibration.from_release_json(json.loads(self.h5.attrs["calibration_json"]),
                                                json.loads(self.h5.attrs["k4a_json"]))

    @cached_property
    def timing(self) -> RigTiming:
        return RigTiming.from_json(json.loads(self.h5.attrs["timing_json"]))

    @cached_property
    def marker_log(self) -> MarkerLog:
        return MarkerLog.from_json(json.loads(self.h5.attrs["marker_log_json"]))

    @cached_property
    def markers_json(self) -> dict:
        return json.loads(self.h5.attrs["markers_json"])

    @property
    def markers(self):
        from egopressure.rig.markers import MarkerLayout

        return MarkerLayout.from_json(self.markers_json)

    def device_timestamps(self, token: str) -> np.ndarray:
        """(N,) int64 µs, device clock of camera `token`."""
        return self.h5[f"cameras/{token}/device_timestamp_us"][()]

    def n_frames(self, token: str) -> int:
        return int(self.h5[f"cameras/{token}"].attrs["n_frames"])

    def color_jpeg(self, token: str, frame: int) -> bytes:
        return read_bytes(self.h5[f"cameras/{token}/color"], frame)

    def color(self, token: str, frame: int) -> np.ndarray:
        """(H, W, 3) uint8 BGR."""
        return cv2.imdecode(np.frombuffer(self.color_jpeg(token, frame), np.uint8), cv2.IMREAD_COLOR)

    def depth(self, token: str, frame: int | slice | None = None) -> np.ndarray:
        """uint16 mm in the depth sensor's frame: (Hd, Wd) for one frame, (N, Hd, Wd) otherwise."""
        ds = self.h5[f"cameras/{token}/depth"]
        return ds[()] if frame is None else ds[frame]

    def ir(self, token: str, frame: int | slice | None = None) -> np.ndarray:
        """uint16 IR intensity: (Hd, Wd) for one frame, (N, Hd, Wd) otherwise."""
        ds = self.h5[f"cameras/{token}/ir"]
        return ds[()] if frame is None else ds[frame]

    def force(self) -> np.ndarray:
        """(M, 105, 185) float32 counts."""
        return self.h5["pressure/force"][()]

    def pressure_timestamps(self) -> np.ndarray:
        """(M,) int64 µs OS arrival time."""
        return self.h5["pressure/os_timestamp_us"][()]
