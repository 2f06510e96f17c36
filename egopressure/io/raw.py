"""The raw-session format (docs/raw-session.md): writer, reader, validation.

`RawSessionWriter` writes what the rig records (the simulator uses it);
`read_raw_session` reads a session's structure and validates everything that
can be checked without decoding images (files vs timestamp tables, monotonic
clocks, the pad grid shape, calibration fields). Decoding every image is the
ingest stage's job (`egopressure.io.ingest`).
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from egopressure.rig.camera import CAMERA_TOKENS, RigCalibration
from egopressure.rig.pad import GRID_COLS, GRID_ROWS
from egopressure.rig.timing import RigTiming

FORMAT = "egopressure-raw/1"
COMPLETE_MARKER = "COMPLETE"
STREAMS = ("color", "depth", "ir")
_EXT = {"color": ".jpg", "depth": ".png", "ir": ".png"}


class RawSessionError(ValueError):
    """A raw session violates docs/raw-session.md; the message names the file."""


# -- metadata types ----------------------------------------------------------


@dataclass(frozen=True)
class SequenceMeta:
    """`sequence.json`: the release's participant block plus what was recorded."""

    name: str
    participant: dict[str, Any]
    gesture: str
    hand_side: str
    repetition: int = 1
    is_calibration: bool = False

    @property
    def participant_id(self) -> str:
        return str(self.participant.get("id", ""))

    def to_json(self) -> dict:
        return {"participant": self.participant, "gesture": self.gesture, "hand_side": self.hand_side,
                "repetition": int(self.repetition), "is_calibration": bool(self.is_calibration)}

    @staticmethod
    def from_json(name: str, d: dict, path: Path | str = "sequence.json") -> "SequenceMeta":
        try:
            meta = SequenceMeta(name=name, participant=dict(d["participant"]), gesture=str(d["gesture"]),
                                hand_side=str(d["hand_side"]), repetition=int(d.get("repetition", 1)),
                                is_calibration=bool(d.get("is_calibration", False)))
        except KeyError as exc:
            raise RawSessionError(f"{path}: field {exc.args[0]!r} is missing") from None
        if meta.hand_side not in ("left", "right"):
            raise RawSessionError(f"{path}: hand_side must be 'left' or 'right', got {meta.hand_side!r}")
        if "id" not in meta.participant:
            raise RawSessionError(f"{path}: participant.id is missing")
        return meta


@dataclass(frozen=True)
class MarkerLog:
    """`marker_log.json`: OS times (µs) of marker switch-on `t0_us` and
    switch-off `t1_us`, and the trigger grid (`trigger_origin_us` + k * period)."""

    t0_us: int
    t1_us: int
    trigger_origin_us: int
    trigger_period_us: int

    def to_json(self) -> dict:
        return {k: int(v) for k, v in self.__dict__.items()}

    @staticmethod
    def from_json(d: dict, path: Path | str = "marker_log.json") -> "MarkerLog":
        try:
            log = MarkerLog(int(d["t0_us"]), int(d["t1_us"]), int(d["trigger_origin_us"]),
                            int(d["trigger_period_us"]))
        except KeyError as exc:
            raise RawSessionError(f"{path}: field {exc.args[0]!r} is missing") from None
        if log.t1_us <= log.t0_us:
            raise RawSessionError(f"{path}: t1_us ({log.t1_us}) must be after t0_us ({log.t0_us})")
        return log


# -- reader ------------------------------------------------------------------


@dataclass(frozen=True)
class RawCameraStream:
    """One camera of one sequence: `frame` (N,) file numbers and
    `device_timestamp_us` (N,) int64, from `frames.csv`."""

    token: str
    dir: Path
    frame: np.ndarray
    device_timestamp_us: np.ndarray

    def path(self, stream: str, frame: int) -> Path:
        return self.dir / stream / f"{int(frame):06d}{_EXT[stream]}"

    @property
    def n_frames(self) -> int:
        return len(self.frame)


@dataclass(frozen=True)
class RawSequence:
    name: str
    dir: Path
    meta: SequenceMeta
    marker_log: MarkerLog
    cameras: dict[str, RawCameraStream]
    pressure_timestamp_us: np.ndarray
    """(M,) int64 OS arrival time of each pad frame."""

    @property
    def pressure_path(self) -> Path:
        return self.dir / "pressure" / "force.npy"

    def load_force(self) -> np.ndarray:
        """(M, 105, 185) float32 raw counts."""
        return np.load(self.pressure_path)

    def files(self) -> list[Path]:
        """Every file of the sequence, sorted."""
        return sorted(p for p in self.dir.rglob("*") if p.is_file())


@dataclass(frozen=True)
class RawSession:
    root: Path
    session_id: str
    rig_name: str
    calibration: RigCalibration
    markers_json: dict
    timing: RigTiming
    sequences: dict[str, RawSequence]
    complete: bool

    @property
    def markers(self):
        """The IR marker layout (`egopressure.rig.markers.MarkerLayout`)."""
        from egopressure.rig.markers import MarkerLayout

        return MarkerLayout.from_json(self.markers_json)

    def rig_files(self) -> list[Path]:
        return sorted(p for p in (self.root / "rig").rglob("*") if p.is_file())

    def sequence_key(self, name: str) -> str:
        """Content hash of a sequence: its files and the rig folder (not paths'
        mtimes: touching a file without changing it keeps the key)."""
        return hash_files(self.rig_files() + self.sequences[name].files(), self.root)


def read_raw_session(root: str | os.PathLike, require_complete: bool = True) -> RawSession:
    """Read and validate a raw session's structure. Raises `RawSessionError`
    naming the offending file on any violation of docs/raw-session.md."""
    root = Path(root)
    if not root.is_dir():
        raise RawSessionError(f"{root}: raw session folder does not exist")
    complete = (root / COMPLETE_MARKER).is_file()
    if require_complete and not complete:
        raise RawSessionError(f"{root / COMPLETE_MARKER}: completion marker missing (session still being written?)")
    sess = _read_json(root / "session.json")
    if sess.get("format") != FORMAT:
        raise RawSessionError(f"{root / 'session.json'}: format must be {FORMAT!r}, got {sess.get('format')!r}")
    calib_json = _read_json(root / "rig" / "calibration.json")
    if "camera_calibrations" not in calib_json:
        raise RawSessionError(f"{root / 'rig' / 'calibration.json'}: field 'camera_calibrations' is missing")
    k4a = {}
    for t in CAMERA_TOKENS:
        p = root / "rig" / "k4a" / f"cam-{t}.k4a_calibration.json"
        if not p.is_file():
            raise RawSessionError(f"{p}: k4a calibration of camera {t!r} is missing")
        k4a[t] = _read_json(p)
    try:
        calibration = RigCalibration.from_release_json(calib_json["camera_calibrations"], k4a)
    except ValueError as exc:
        raise RawSessionError(f"{root / 'rig' / 'calibration.json'}: {exc}") from None
    markers_json = _read_json(root / "rig" / "markers.json")
    try:
        timing = RigTiming.from_json(_read_json(root / "rig" / "rig.json"))
    except ValueError as exc:
        raise RawSessionError(f"{root / 'rig' / 'rig.json'}: {exc}") from None
    names = sess.get("sequences")
    if not isinstance(names, list) or not names:
        raise RawSessionError(f"{root / 'session.json'}: 'sequences' must be a non-empty list")
    sequences = {n: _read_sequence(root / n, n) for n in names}
    return RawSession(root, str(sess.get("session", root.name)), str(sess.get("rig", "")), calibration,
                      markers_json, timing, sequences, complete)


def _read_sequence(d: Path, name: str) -> RawSequence:
    if not d.is_dir():
        raise RawSessionError(f"{d}: sequence folder listed in session.json is missing")
    meta = SequenceMeta.from_json(name, _read_json(d / "sequence.json"), d / "sequence.json")
    log = MarkerLog.from_json(_read_json(d / "marker_log.json"), d / "marker_log.json")
    cameras = {}
    for t in CAMERA_TOKENS:
        cdir = d / f"cam-{t}"
        if not cdir.is_dir():
            raise RawSessionError(f"{cdir}: camera {t!r} is missing from sequence {name!r}")
        table = cdir / "frames.csv"
        frame, ts = _read_table(table, ("frame", "device_timestamp_us"))
        if len(frame) == 0:
            raise RawSessionError(f"{table}: camera {t!r} recorded no frames")
        if not np.array_equal(frame, np.arange(len(frame))):
            raise RawSessionError(f"{table}: column 'frame' must be 0, 1, 2, ... (contiguous file numbers)")
        _check_monotonic(ts, table, "device_timestamp_us")
        stream = RawCameraStream(t, cdir, frame, ts)
        for s in STREAMS:
            sdir = cdir / s
            present = {p.name for p in sdir.iterdir()} if sdir.is_dir() else set()
            expected = {stream.path(s, f).name for f in frame}
            missing = sorted(expected - present)
            extra = sorted(present - expected)
            if missing:
                raise RawSessionError(f"{sdir}: {len(missing)} frame file(s) listed in {table.name} are missing, "
                                      f"first {missing[0]}")
            if extra:
                raise RawSessionError(f"{sdir}: {len(extra)} file(s) not listed in {table.name}, first {extra[0]}")
        cameras[t] = stream
    ptable = d / "pressure" / "timestamps.csv"
    pframe, pts = _read_table(ptable, ("frame", "os_timestamp_us"))
    if not np.array_equal(pframe, np.arange(len(pframe))):
        raise RawSessionError(f"{ptable}: column 'frame' must be 0, 1, 2, ...")
    _check_monotonic(pts, ptable, "os_timestamp_us")
    fpath = d / "pressure" / "force.npy"
    shape, dtype = _npy_header(fpath)
    if len(shape) != 3 or shape[1:] != (GRID_ROWS, GRID_COLS):
        raise RawSessionError(f"{fpath}: pad grid must be (N, {GRID_ROWS}, {GRID_COLS}), got {shape}")
    if dtype != np.float32:
        raise RawSessionError(f"{fpath}: pad grid must be float32 counts, got {dtype}")
    if shape[0] != len(pts):
        raise RawSessionError(f"{fpath}: {shape[0]} pad frames but {ptable.name} has {len(pts)} rows")
    return RawSequence(name, d, meta, log, cameras, pts)


def _read_json(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except FileNotFoundError:
        raise RawSessionError(f"{path}: file is missing") from None
    except json.JSONDecodeError as exc:
        raise RawSessionError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(d, dict):
        raise RawSessionError(f"{path}: expected a JSON object")
    return d


def _read_table(path: Path, columns: tuple[str, str]) -> tuple[np.ndarray, np.ndarray]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RawSessionError(f"{path}: timestamp table is missing") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or tuple(c.strip() for c in rows[0]) != columns:
        raise RawSessionError(f"{path}: header must be {','.join(columns)}")
    a, b = [], []
    for i, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        try:
            x, y = row
            a.append(int(x))
            b.append(int(y))
        except ValueError:
            raise RawSessionError(f"{path}: line {i}: expected two integers, got {','.join(row)!r}") from None
    return np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)


def _check_monotonic(ts: np.ndarray, path: Path, column: str) -> None:
    if len(ts) > 1:
        bad = np.flatnonzero(np.diff(ts) <= 0)
        if len(bad):
            i = int(bad[0])
            raise RawSessionError(f"{path}: {column} not strictly increasing at frame {i + 1} "
                                  f"({ts[i]} -> {ts[i + 1]})")


def _npy_header(path: Path) -> tuple[tuple[int, ...], np.dtype]:
    try:
        with open(path, "rb") as f:
            major, _ = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(f)
    except FileNotFoundError:
        raise RawSessionError(f"{path}: pad stream is missing") from None
    except ValueError as exc:
        raise RawSessionError(f"{path}: not a valid .npy array ({exc})") from None
    return tuple(shape), np.dtype(dtype)


def hash_files(files: list[Path], root: Path) -> str:
    """Content hash of `files` (relative names + bytes)."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    for p in sorted(files):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        with open(p, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
    return h.hexdigest()


# -- writer ------------------------------------------------------------------


class RawSessionWriter:
    """Writes a session in the raw layout. Call `write_rig`, then per sequence
    `sequence(...)` and its methods, then `finish()` (writes COMPLETE last)."""

    def __init__(self, root: str | os.PathLike, session_id: str, rig_name: str = "egopressure-rig",
                 jpeg_quality: int = 92, created_utc: str | None = None):
        """`created_utc` fixes the timestamps written into session.json and
        COMPLETE (ISO 8601); None uses the current time. A simulator passes a
        fixed value so the same seed gives byte-identical output."""
        self.root = Path(root)
        self.created_utc = created_utc
        self.session_id = session_id
        self.rig_name = rig_name
        self.jpeg_quality = int(jpeg_quality)
        self._sequences: list[str] = []
        if (self.root / COMPLETE_MARKER).exists():
            raise RawSessionError(f"{self.root}: already holds a complete session; refusing to overwrite")
        self.root.mkdir(parents=True, exist_ok=True)

    def write_rig(self, calibration: RigCalibration, markers_json: dict, timing: RigTiming) -> None:
        rig = self.root / "rig"
        (rig / "k4a").mkdir(parents=True, exist_ok=True)
        _write_json(rig / "calibration.json", {"camera_calibrations": calibration.to_release_json()})
        for t in CAMERA_TOKENS:
            _write_json(rig / "k4a" / f"cam-{t}.k4a_calibration.json", calibration[t].to_k4a_json())
        _write_json(rig / "markers.json", markers_json)
        _write_json(rig / "rig.json", timing.to_json())

    def sequence(self, meta: SequenceMeta) -> "RawSequenceWriter":
        self._sequences.append(meta.name)
        return RawSequenceWriter(self.root / meta.name, meta, self.jpeg_quality)

    def finish(self) -> Path:
        now = self.created_utc or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        _write_json(self.root / "session.json", {
            "format": FORMAT, "session": self.session_id, "rig": self.rig_name,
            "created_utc": now, "sequences": list(self._sequences)})
        n = sum(1 for p in self.root.rglob("*") if p.is_file())
        _write_json(self.root / COMPLETE_MARKER, {"written_utc": now, "files": n})
        return self.root


@dataclass
class RawSequenceWriter:
    dir: Path
    meta: SequenceMeta
    jpeg_quality: int = 92
    _timestamps: dict[str, list[int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        _write_json(self.dir / "sequence.json", self.meta.to_json())

    def write_marker_log(self, log: MarkerLog) -> None:
        _write_json(self.dir / "marker_log.json", log.to_json())

    def write_pressure(self, force_counts: np.ndarray, os_timestamp_us: np.ndarray) -> None:
        """`force_counts` (M, 105, 185) float32 counts, `os_timestamp_us` (M,) int."""
        force = np.ascontiguousarray(force_counts, dtype=np.float32)
        if force.ndim != 3 or force.shape[1:] != (GRID_ROWS, GRID_COLS):
            raise ValueError(f"pressure: force grid must be (M, {GRID_ROWS}, {GRID_COLS}), got {force.shape}")
        ts = np.asarray(os_timestamp_us, dtype=np.int64)
        if len(ts) != len(force):
            raise ValueError(f"pressure: {len(force)} grids but {len(ts)} timestamps")
        d = self.dir / "pressure"
        d.mkdir(exist_ok=True)
        np.save(d / "force.npy", force)
        _write_table(d / "timestamps.csv", ("frame", "os_timestamp_us"), np.arange(len(ts)), ts)

    def write_frame(self, token: str, device_timestamp_us: int, color: np.ndarray | bytes,
                    depth_mm: np.ndarray, ir: np.ndarray) -> int:
        """Append one received frame of camera `token`; returns its file number.

        `color`: (H, W, 3) uint8 BGR (JPEG-encoded here) or already-encoded JPEG
        bytes; `depth_mm`, `ir`: (Hd, Wd) uint16."""
        if token not in CAMERA_TOKENS:
            raise ValueError(f"unknown camera token {token!r}")
        ts = self._timestamps.setdefault(token, [])
        frame = len(ts)
        cdir = self.dir / f"cam-{token}"
        for s in STREAMS:
            (cdir / s).mkdir(parents=True, exist_ok=True)
        if isinstance(color, (bytes, bytearray)):
            jpg = bytes(color)
        else:
            ok, buf = cv2.imencode(".jpg", np.asarray(color), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise ValueError(f"camera {token!r}: could not JPEG-encode frame {frame}")
            jpg = buf.tobytes()
        (cdir / "color" / f"{frame:06d}.jpg").write_bytes(jpg)
        for s, img in (("depth", depth_mm), ("ir", ir)):
            img = np.asarray(img)
            if img.dtype != np.uint16 or img.ndim != 2:
                raise ValueError(f"camera {token!r}: {s} frame must be a 2-D uint16 image, got {img.dtype} {img.shape}")
            ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            if not ok:
                raise ValueError(f"camera {token!r}: could not PNG-encode {s} frame {frame}")
            (cdir / s / f"{frame:06d}.png").write_bytes(buf.tobytes())
        ts.append(int(device_timestamp_us))
        return frame

    def close(self) -> None:
        """Write every camera's frames.csv (call after the last frame)."""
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


__all__ = [
    "COMPLETE_MARKER", "FORMAT", "MarkerLog", "RawCameraStream", "RawSequence", "RawSession",
    "RawSessionError", "RawSessionWriter", "RawSequenceWriter", "SequenceMeta", "hash_files",
    "read_raw_session",
]
