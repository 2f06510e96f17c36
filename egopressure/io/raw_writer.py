"""Writing the raw-session format (docs/raw-session.md): what the rig records,
as the simulator and the tests write it. `RawSessionWriter` takes the rig
(`write_rig`), then per sequence a `RawSequenceWriter` (`sequence(...)`), then
`finish()`, which writes COMPLETE last. The reader is `egopressure.io.raw`."""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from egopressure.io.k4a import K4aDeviceConfig
from egopressure.io.k4a_writer import K4aRecordingWriter
from egopressure.io.raw import (COMPLETE_MARKER, FORMAT, LAYOUTS, STREAMS, MarkerLog, RawSessionError, SequenceMeta,
                                jpeg_size, recording_path)
from egopressure.rig.camera import CAMERA_TOKENS, RigCalibration, token_to_key
from egopressure.rig.pad import GRID_COLS, GRID_ROWS
from egopressure.rig.timing import RigTiming


@dataclass(frozen=True)
class RecordingDevice:
    """How one camera records in an "mkv" session: its k4arecorder settings
    (modes, wired sync, delays, serial) and its factory calibration JSON."""

    config: K4aDeviceConfig
    calibration_json: dict


class RawSessionWriter:
    """Writes a session in the raw layout. Call `write_rig`, then per sequence
    `sequence(...)` and its methods, then `finish()` (writes COMPLETE last).

    `layout`: "frames" (frame folders) or "mkv" (one k4arecorder MKV per
    camera; `write_rig` then needs each camera's `RecordingDevice`)."""

    def __init__(self, root: str | os.PathLike, session_id: str, rig_name: str = "egopressure-rig",
                 jpeg_quality: int = 92, created_utc: str | None = None, layout: str = "frames"):
        """`created_utc` fixes the timestamps written into session.json and
        COMPLETE (ISO 8601); None uses the current time. A simulator passes a
        fixed value so the same seed gives byte-identical output."""
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.root = Path(root)
        self.created_utc = created_utc
        self.session_id = session_id
        self.rig_name = rig_name
        self.jpeg_quality = int(jpeg_quality)
        self.layout = layout
        self.devices: dict[str, RecordingDevice] = {}
        self._sequences: list[str] = []
        if (self.root / COMPLETE_MARKER).exists():
            raise RawSessionError(f"{self.root}: already holds a complete session; refusing to overwrite")
        self.root.mkdir(parents=True, exist_ok=True)

    def write_rig(self, calibration: RigCalibration, markers_json: dict, timing: RigTiming,
                  devices: dict[str, RecordingDevice] | None = None) -> None:
        rig = self.root / "rig"
        rig.mkdir(parents=True, exist_ok=True)
        if self.layout == "frames":
            (rig / "k4a").mkdir(exist_ok=True)
            _write_json(rig / "calibration.json", {"camera_calibrations": calibration.to_release_json()})
            for t in CAMERA_TOKENS:
                _write_json(rig / "k4a" / f"cam-{t}.k4a_calibration.json", calibration[t].to_k4a_json())
        else:
            missing = [t for t in CAMERA_TOKENS if t not in (devices or {})]
            if missing:
                raise ValueError(f"an mkv session needs every camera's RecordingDevice; missing {missing}")
            self.devices = dict(devices)
            # Only the poses: intrinsics and DepthToColor travel in each recording's factory calibration.
            blocks = {}
            for t in CAMERA_TOKENS:
                full = calibration[t].to_release_json()
                blocks[token_to_key(t)] = {k: full[k] for k in ("ModelViewMatrix", "SerialNo") if k in full}
            _write_json(rig / "calibration.json", {"camera_calibrations": blocks})
        _write_json(rig / "markers.json", markers_json)
        _write_json(rig / "rig.json", timing.to_json())

    def sequence(self, meta: SequenceMeta) -> "RawSequenceWriter":
        self._sequences.append(meta.name)
        return RawSequenceWriter(self.root / meta.name, meta, self.jpeg_quality, self.devices if self.layout == "mkv"
                                 else None)

    def finish(self) -> Path:
        now = self.created_utc or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        sess = {"format": FORMAT, "session": self.session_id, "rig": self.rig_name, "created_utc": now,
                "sequences": list(self._sequences)}
        if self.layout != "frames":
            sess["layout"] = self.layout
        _write_json(self.root / "session.json", sess)
        n = sum(1 for p in self.root.rglob("*") if p.is_file())
        complete: dict[str, Any] = {"written_utc": now, "files": n}
        if self.layout == "mkv":
            complete["recordings"] = {p.relative_to(self.root).as_posix(): p.stat().st_size
                                      for name in self._sequences for p in sorted((self.root / name).glob("cam-*.mkv"))}
        _write_json(self.root / COMPLETE_MARKER, complete)
        return self.root


@dataclass
class RawSequenceWriter:
    """Writes one sequence; `devices` set: the cameras go into MKVs (mkv layout)."""

    dir: Path
    meta: SequenceMeta
    jpeg_quality: int = 92
    devices: dict[str, RecordingDevice] | None = None
    _timestamps: dict[str, list[int]] = field(default_factory=dict)
    _recorders: dict[str, K4aRecordingWriter] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        _write_json(self.dir / "sequence.json", self.meta.to_json())

    def write_marker_log(self, log: MarkerLog) -> None:
        _write_json(self.dir / "marker_log.json", log.to_json())

    def write_pressure(self, force_counts: np.ndarray, os_timestamp_us: np.ndarray) -> None:
        """`force_counts` (M, 105, 185) float32 counts, `os_timestamp_us` (M,) int, increasing."""
        force = np.ascontiguousarray(force_counts, dtype=np.float32)
        if force.ndim != 3 or force.shape[1:] != (GRID_ROWS, GRID_COLS):
            raise ValueError(f"pressure: force grid must be (M, {GRID_ROWS}, {GRID_COLS}), got {force.shape}")
        ts = np.asarray(os_timestamp_us, dtype=np.int64)
        if len(ts) != len(force):
            raise ValueError(f"pressure: {len(force)} grids but {len(ts)} timestamps")
        if len(ts) > 1 and np.any(np.diff(ts) <= 0):
            raise ValueError("pressure: os_timestamp_us must be strictly increasing")
        d = self.dir / "pressure"
        d.mkdir(exist_ok=True)
        np.save(d / "force.npy", force)
        _write_table(d / "timestamps.csv", ("frame", "os_timestamp_us"), np.arange(len(ts)), ts)

    def write_frame(self, token: str, device_timestamp_us: int, color: np.ndarray | bytes,
                    depth_mm: np.ndarray, ir: np.ndarray) -> int:
        """Append one received frame of camera `token`; returns its file number.

        `color`: (H, W, 3) uint8 BGR (JPEG-encoded here) or already-encoded JPEG
        bytes; `depth_mm`, `ir`: (Hd, Wd) uint16; `device_timestamp_us`: the
        device clock at the frame's exposure (in an MKV: the depth/IR image's)."""
        if token not in CAMERA_TOKENS:
            raise ValueError(f"unknown camera token {token!r}")
        ts = self._timestamps.setdefault(token, [])
        frame = len(ts)
        if isinstance(color, (bytes, bytearray)):
            jpg = bytes(color)
        else:
            ok, buf = cv2.imencode(".jpg", np.asarray(color), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise ValueError(f"camera {token!r}: could not JPEG-encode frame {frame}")
            jpg = buf.tobytes()
        for s, img in (("depth", depth_mm), ("ir", ir)):
            img = np.asarray(img)
            if img.dtype != np.uint16 or img.ndim != 2:
                raise ValueError(f"camera {token!r}: {s} frame must be a 2-D uint16 image, got {img.dtype} {img.shape}")
        if self.devices is not None:
            self._recorder(token, jpg, np.asarray(depth_mm)).write_capture(jpg, np.asarray(depth_mm), np.asarray(ir),
                                                                          int(device_timestamp_us))
            ts.append(int(device_timestamp_us))
            return frame
        cdir = self.dir / f"cam-{token}"
        for s in STREAMS:
            (cdir / s).mkdir(parents=True, exist_ok=True)
        (cdir / "color" / f"{frame:06d}.jpg").write_bytes(jpg)
        for s, img in (("depth", depth_mm), ("ir", ir)):
            ok, buf = cv2.imencode(".png", np.asarray(img), [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if not ok:
                raise ValueError(f"camera {token!r}: could not PNG-encode {s} frame {frame}")
            (cdir / s / f"{frame:06d}.png").write_bytes(buf.tobytes())
        ts.append(int(device_timestamp_us))
        return frame

    def _recorder(self, token: str, jpg: bytes, depth: np.ndarray) -> K4aRecordingWriter:
        if token not in self._recorders:
            h, w = jpeg_size(jpg, f"camera {token!r}")
            dev = self.devices[token]
            self._recorders[token] = K4aRecordingWriter(recording_path(self.dir, token), dev.config, (w, h),
                                                        (depth.shape[1], depth.shape[0]), dev.calibration_json)
        return self._recorders[token]

    def close(self) -> None:
        """Write every camera's frames.csv, or close its MKV (call after the last frame)."""
        for rec in self._recorders.values():
            rec.close()
        self._recorders.clear()
        if self.devices is not None:
            return
        for token, ts in self._timestamps.items():
            _write_table(self.dir / f"cam-{token}" / "frames.csv", ("frame", "device_timestamp_us"),
                         np.arange(len(ts)), np.asarray(ts))


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def _write_table(path: Path, header: tuple[str, str], a: np.ndarray, b: np.ndarray) -> None:
    lines = [",".join(header)] + [f"{int(x)},{int(y)}" for x, y in zip(a, b)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


__all__ = ["RawSequenceWriter", "RawSessionWriter", "RecordingDevice"]
