"""Ingest: one raw sequence -> the `ingest` stage file (the stage:
`egopressure.stages.ingest`).

Both raw layouts (docs/raw-session.md) give the same file. Frame folders:
every image is decoded once to validate it (an unreadable or truncated file
fails the stage, naming the file). k4arecorder MKVs: each file is demuxed
once; depth and IR arrive raw (their block sizes are checked), and every MJPG
frame is checked for its frame header (size = the calibration's), its end
marker, and entropy-decoded once at 1/8 scale (the whole bitstream is
decoded, only the inverse DCT is reduced: the same check as a full decode at
a fraction of its cost). Colour frames are stored as their original JPEG
bytes, depth and IR as chunked uint16 arrays (compressed unless
`compression` is 'none'). Decoding runs on a
thread pool of `workers` threads (OpenCV releases the GIL). A dropped frame
(a gap of two or more trigger periods in a camera's device clock) is
recorded, not an error; so is, in an MKV, an incomplete capture (an image
without its partners), which becomes a dropped frame.

Layout of `ingest.h5`:

```
attrs: session, sequence_json, calibration_json, k4a_json, markers_json,
       timing_json, marker_log_json; from an MKV session also recordings_json
       (per camera: file name, tags, device settings; provenance only)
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
from typing import Literal

import cv2
import h5py
import numpy as np

from egopressure.configbase import ConfigBase
from egopressure.io.k4a import CaptureStats, K4aError
from egopressure.io.raw import MarkerLog, RawSequence, RawSession, RawSessionError, SequenceMeta, jpeg_size
from egopressure.io.store import SequenceStore, StageWriter, read_bytes, write_array, write_bytes_list
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CAMERA_TOKENS, RigCalibration
from egopressure.rig.timing import RigTiming

class IngestConfig(ConfigBase):
    """Ingest: raw session -> store."""

    workers: int = 2
    """Threads decoding images in parallel (validation); 1 decodes in the stage's own thread."""
    compression: Literal["none", "lzf", "gzip"] = "none"
    """HDF5 filter for depth and IR frames: 'none' (stored raw), 'lzf' or 'gzip'. Measured on the simulated
    session at the rig's colour : depth size ratio (benchmarks/ingest.py --color-scale 0.5 --depth-scale 0.5,
    one thread): MKV ingest ran at 1.03x the rate of decoding its MJPG frames raw, 0.38x with lzf, which
    compressed the (noisy, 16-bit) depth and IR only 1.06-1.44x. A store short of disk sets 'lzf'."""
    gap_factor: float = 1.5
    """A device-clock step above gap_factor x trigger period marks dropped frames."""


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


def _read_mjpg(data: bytes, where: str) -> tuple[int, int]:
    """Validate one MJPG frame of an MKV (see the module docstring); (H, W)."""
    try:
        size = jpeg_size(data, where)
    except (ValueError, IndexError):
        raise RawSessionError(f"{where}: colour frame is not a JPEG (no frame header)") from None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
    if img is None or not data.rstrip(b"\0").endswith(b"\xff\xd9"):
        raise RawSessionError(f"{where}: unreadable or truncated colour frame")
    return size


@dataclass
class _Camera:
    """One camera's frames, read and validated, ready to store."""

    device_timestamp_us: np.ndarray
    colors: list[bytes]
    depth: np.ndarray
    ir: np.ndarray
    image_bytes: int
    incomplete: int = 0


def _map(pool: ThreadPoolExecutor | None, fn, items) -> list:
    return list(pool.map(fn, items)) if pool is not None else [fn(x) for x in items]


def _read_frame_folder(seq: RawSequence, token: str, calib, pool) -> _Camera:
    cam = seq.cameras[token]
    colors = _map(pool, _read_color, [cam.path("color", i) for i in cam.frame])
    for (_, size), i in zip(colors, cam.frame):
        if size != (calib.color.height, calib.color.width):
            raise RawSessionError(f"{cam.path('color', i)}: colour frame is {size[1]}x{size[0]}, "
                                  f"calibration says {calib.color.width}x{calib.color.height}")
    total = sum(len(c[0]) for c in colors)
    out = {}
    for stream in ("depth", "ir"):
        paths = [cam.path(stream, i) for i in cam.frame]
        frames = _map(pool, lambda p: _decode(p, cv2.IMREAD_UNCHANGED, stream), paths)
        want = (calib.depth.height, calib.depth.width)
        for img, p in zip(frames, paths):
            if img.dtype != np.uint16 or img.shape != want:
                raise RawSessionError(f"{p}: {stream} frame must be uint16 {want[1]}x{want[0]}, "
                                      f"got {img.dtype} {img.shape[1] if img.ndim > 1 else '?'}x{img.shape[0]}")
        out[stream] = np.stack(frames)
        total += sum(os.path.getsize(p) for p in paths)
    return _Camera(cam.device_timestamp_us, [c[0] for c in colors], out["depth"], out["ir"], total)


def _read_recording(seq: RawSequence, token: str, calib, pool) -> _Camera:
    rec = seq.recordings[token]
    stats = CaptureStats()
    ts, colors, depth, ir = [], [], [], []
    try:
        for cap in rec.captures(stats):
            ts.append(cap.device_timestamp_us)
            colors.append(cap.color_jpeg)
            depth.append(cap.depth)
            ir.append(cap.ir)
    except K4aError as exc:
        raise RawSessionError(str(exc)) from None
    if not ts:
        raise RawSessionError(f"{rec.path}: recording holds no complete capture (colour, depth and IR)")
    want = (calib.color.height, calib.color.width)
    sizes = _map(pool, lambda a: _read_mjpg(a[1], f"{rec.path}: track COLOR, capture {a[0]}"),
                 list(enumerate(colors)))
    for i, size in enumerate(sizes):
        if size != want:
            raise RawSessionError(f"{rec.path}: track COLOR, capture {i}: colour frame is {size[1]}x{size[0]}, "
                                  f"the calibration says {want[1]}x{want[0]}")
    total = sum(len(c) for c in colors) + 2 * sum(d.nbytes for d in depth)
    return _Camera(np.asarray(ts, dtype=np.int64), colors, np.stack(depth), np.stack(ir), total,
                   sum(stats.incomplete.values()))


def ingest_sequence(session: RawSession, seq: RawSequence, cfg: IngestConfig, out: StageWriter,
                    progress: Progress = NULL_PROGRESS) -> None:
    """Read and validate every stream of `seq` and write them into the stage file of `out` (layout: the module docstring)."""
    t_start = time.perf_counter()
    f = out.h5
    f.attrs["session"] = session.session_id
    f.attrs["sequence_json"] = json.dumps({"name": seq.name, **seq.meta.to_json()})
    f.attrs["calibration_json"] = json.dumps(session.calibration.to_release_json())
    f.attrs["k4a_json"] = json.dumps({t: session.calibration[t].to_k4a_json() for t in CAMERA_TOKENS})
    f.attrs["markers_json"] = json.dumps(session.markers_json)
    f.attrs["timing_json"] = json.dumps(session.timing.to_json())
    f.attrs["marker_log_json"] = json.dumps(seq.marker_log.to_json())
    if seq.layout == "mkv":  # provenance: what each recording's tags said
        f.attrs["recordings_json"] = json.dumps({t: {"file": r.path.name, "tags": r.tags,
                                                     "device": r.device.__dict__} for t, r in seq.recordings.items()})
    compression = None if cfg.compression == "none" else cfg.compression
    period = session.timing.trigger_period_us
    total_bytes = 0
    n_total = len(CAMERA_TOKENS)
    read = _read_recording if seq.layout == "mkv" else _read_frame_folder
    pool = ThreadPoolExecutor(cfg.workers) if cfg.workers > 1 else None
    try:
        for done, token in enumerate(CAMERA_TOKENS, start=1):
            calib = session.calibration[token]
            cam = read(seq, token, calib, pool)
            g = f.create_group(f"cameras/{token}")
            g.create_dataset("device_timestamp_us", data=cam.device_timestamp_us)
            write_bytes_list(g, "color", cam.colors)
            write_array(g, "depth", cam.depth, chunk_frames=1, compression=compression)
            write_array(g, "ir", cam.ir, chunk_frames=1, compression=compression)
            total_bytes += cam.image_bytes
            n = len(cam.device_timestamp_us)
            steps = np.diff(cam.device_timestamp_us)
            gaps = np.flatnonzero(steps > cfg.gap_factor * period)
            n_dropped = int(np.sum(np.round(steps[gaps] / period) - 1)) if len(gaps) else 0
            g.attrs["n_frames"] = n
            g.attrs["n_dropped"] = n_dropped
            g.attrs["dropped_before"] = (gaps + 1).astype(np.int64)
            g.attrs["color_size"] = [calib.color.height, calib.color.width]
            g.attrs["depth_size"] = [calib.depth.height, calib.depth.width]
            out.metrics[f"frames_{token}"] = n
            out.metrics[f"dropped_{token}"] = n_dropped
            if seq.layout == "mkv":
                out.metrics[f"incomplete_captures_{token}"] = cam.incomplete
            progress.advance("ingest cameras", done, n_total)
    finally:
        if pool is not None:
            pool.shutdown()
    force = seq.load_force()
    bad = np.flatnonzero(~np.isfinite(force).all(axis=(1, 2)))
    if len(bad):
        raise RawSessionError(f"{seq.pressure_path}: pad frame {int(bad[0])} holds non-finite counts")
    p = f.create_group("pressure")
    write_array(p, "force", force, chunk_frames=8, compression=compression)
    p.create_dataset("os_timestamp_us", data=seq.pressure_timestamp_us)
    elapsed = time.perf_counter() - t_start
    out.metrics["pad_frames"] = len(force)
    out.metrics["image_mb"] = total_bytes / 1e6
    out.metrics["raw_mb"] = (total_bytes + os.path.getsize(seq.pressure_path)) / 1e6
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
