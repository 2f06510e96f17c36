"""The raw-session format (docs/raw-session.md): reader and validation (the
writer: `egopressure.io.raw_writer`).

A session records its cameras in one of two layouts (`session.json`
"layout"): "frames" (per camera a folder of JPEG/PNG files and a timestamp
table) or "mkv" (per camera one k4arecorder MKV, `egopressure.io.k4a`).

`read_raw_session` reads a session's structure and validates everything that
can be checked without decoding images (files vs timestamp tables, monotonic
clocks, the pad grid shape, calibration fields; for MKV recordings their
header: tracks, tags, modes, factory calibration, and that each file is
whole). Decoding every image is the ingest stage's job (`egopressure.io.ingest`).
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from egopressure.io.k4a import K4aError, K4aRecording
from egopressure.rig.camera import CAMERA_TOKENS, CameraCalibration, RigCalibration, model_view_matrix, token_to_key
from egopressure.rig.pad import GRID_COLS, GRID_ROWS
from egopressure.rig.timing import RigTiming

FORMAT = "egopressure-raw/1"
COMPLETE_MARKER = "COMPLETE"
STREAMS = ("color", "depth", "ir")
LAYOUTS = ("frames", "mkv")
"""Camera layouts of a session: frame folders, or one k4arecorder MKV per camera."""
_EXT = {"color": ".jpg", "depth": ".png", "ir": ".png"}
_INTRINSIC_FIELDS = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4", "k5", "k6", "p1", "p2", "ImageSizeX",
                     "ImageSizeY", "DepthToColor")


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


def recording_path(seq_dir: Path, token: str) -> Path:
    """The MKV of camera `token` in a sequence folder of an "mkv" session."""
    return seq_dir / f"cam-{token}.mkv"


@dataclass(frozen=True)
class RawSequence:
    """One sequence. `cameras` (frame-folder layout) or `recordings` (MKV
    layout, headers read) holds its cameras, keyed by token; the other is empty."""

    name: str
    dir: Path
    meta: SequenceMeta
    marker_log: MarkerLog
    cameras: dict[str, RawCameraStream]
    pressure_timestamp_us: np.ndarray
    """(M,) int64 OS arrival time of each pad frame."""
    recordings: dict[str, K4aRecording] = field(default_factory=dict)

    @property
    def layout(self) -> str:
        return "mkv" if self.recordings else "frames"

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
    layout: str = "frames"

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
    layout = sess.get("layout", "frames")
    if layout not in LAYOUTS:
        raise RawSessionError(f"{root / 'session.json'}: layout must be one of {LAYOUTS}, got {layout!r}")
    calib_json = _read_json(root / "rig" / "calibration.json")
    if "camera_calibrations" not in calib_json:
        raise RawSessionError(f"{root / 'rig' / 'calibration.json'}: field 'camera_calibrations' is missing")
    markers_json = _read_json(root / "rig" / "markers.json")
    rig_json = _read_json(root / "rig" / "rig.json")
    names = sess.get("sequences")
    if not isinstance(names, list) or not names:
        raise RawSessionError(f"{root / 'session.json'}: 'sequences' must be a non-empty list")
    sequences = {n: _read_sequence(root / n, n, layout) for n in names}
    if layout == "frames":
        calibration = _frames_calibration(root, calib_json)
    else:
        calibration, rig_json = _mkv_rig(root, calib_json, rig_json, sequences)
        if complete:
            _check_complete_listing(root, sequences)
    try:
        timing = RigTiming.from_json(rig_json)
    except ValueError as exc:
        raise RawSessionError(f"{root / 'rig' / 'rig.json'}: {exc}") from None
    return RawSession(root, str(sess.get("session", root.name)), str(sess.get("rig", "")), calibration,
                      markers_json, timing, sequences, complete, layout)


def _frames_calibration(root: Path, calib_json: dict) -> RigCalibration:
    k4a = {}
    for t in CAMERA_TOKENS:
        p = root / "rig" / "k4a" / f"cam-{t}.k4a_calibration.json"
        if not p.is_file():
            raise RawSessionError(f"{p}: k4a calibration of camera {t!r} is missing")
        k4a[t] = _read_json(p)
    try:
        return RigCalibration.from_release_json(calib_json["camera_calibrations"], k4a)
    except ValueError as exc:
        raise RawSessionError(f"{root / 'rig' / 'calibration.json'}: {exc}") from None


def _mkv_rig(root: Path, calib_json: dict, rig_json: dict, sequences: dict[str, "RawSequence"]
             ) -> tuple[RigCalibration, dict]:
    """The rig of an MKV session: each device's intrinsics and DepthToColor from
    its recordings' factory calibration (the same in every sequence), its pose
    from rig/calibration.json, its exposure delay from the wired-sync tags."""
    cal_path = root / "rig" / "calibration.json"
    rig_path = root / "rig" / "rig.json"
    blocks = calib_json["camera_calibrations"]
    first_seq = next(iter(sequences.values()))
    cams, delays = {}, {}
    for t in CAMERA_TOKENS:
        rec = first_seq.recordings[t]
        for seq in sequences.values():
            other = seq.recordings[t]
            if other.device != rec.device or other.calibration_json != rec.calibration_json:
                raise RawSessionError(f"{other.path}: device settings or factory calibration differ from those of "
                                      f"{rec.path}: a session records each camera with one device and one mode")
        key = token_to_key(t)
        block = blocks.get(key)
        if not isinstance(block, dict):
            raise RawSessionError(f"{cal_path}: camera {key!r} is missing from camera_calibrations")
        extra = [f for f in _INTRINSIC_FIELDS if f in block]
        if extra:
            raise RawSessionError(f"{cal_path}: camera {key!r} holds {extra[0]!r}: in an MKV session intrinsics and "
                                  f"DepthToColor come from the recordings' factory calibration")
        serial = str(block.get("SerialNo", ""))
        if serial and rec.device.serial and serial != rec.device.serial:
            raise RawSessionError(f"{rec.path}: recorded by device {rec.device.serial!r}, but {cal_path} gives camera "
                                  f"{key!r} SerialNo {serial!r}")
        try:
            w2c = model_view_matrix(t, block)
        except ValueError as exc:
            raise RawSessionError(f"{cal_path}: {exc}") from None
        cams[t] = CameraCalibration(t, rec.color_intrinsics, rec.depth_intrinsics, rec.depth_to_color, w2c,
                                    serial or rec.device.serial)
        delay = rec.device.ir_exposure_delay_us
        if delay is None:
            raise RawSessionError(f"{rec.path}: K4A_WIRED_SYNC_MODE is STANDALONE: the camera is not on the rig's "
                                  f"trigger, so its frames cannot be placed on the trigger grid")
        delays[t] = delay
    rig_json = dict(rig_json)
    given = rig_json.get("exposure_delay_us")
    if given is not None:
        for t in CAMERA_TOKENS:
            if t in given and int(given[t]) != delays[t]:
                rec = first_seq.recordings[t]
                raise RawSessionError(
                    f"{rig_path}: exposure_delay_us[{t!r}] is {given[t]}, but {rec.path} records wired-sync mode "
                    f"{rec.device.wired_sync_mode} (subordinate delay {rec.device.subordinate_delay_us} µs) and depth "
                    f"delay {rec.device.depth_delay_us} µs: its IR exposes {delays[t]} µs after the trigger")
    rig_json["exposure_delay_us"] = delays
    return RigCalibration(cams), rig_json


def _check_complete_listing(root: Path, sequences: dict[str, "RawSequence"]) -> None:
    """COMPLETE of an MKV session lists every recording with its size: a file
    still being copied, or cut short, does not match."""
    path = root / COMPLETE_MARKER
    listing = _read_json(path).get("recordings")
    if not isinstance(listing, dict):
        raise RawSessionError(f"{path}: field 'recordings' (each MKV with its size in bytes) is missing")
    present = {}
    for seq in sequences.values():
        for rec in seq.recordings.values():
            present[rec.path.relative_to(root).as_posix()] = rec.path.stat().st_size
    for rel, size in present.items():
        if rel not in listing:
            raise RawSessionError(f"{root / rel}: recording not listed in {path}")
        if int(listing[rel]) != size:
            raise RawSessionError(f"{root / rel}: {size} bytes, but {path} lists {listing[rel]}: truncated or still "
                                  f"being copied")
    for rel in listing:
        if rel not in present:
            raise RawSessionError(f"{root / rel}: listed in {path} but not part of the session")


def _read_sequence(d: Path, name: str, layout: str = "frames") -> RawSequence:
    if not d.is_dir():
        raise RawSessionError(f"{d}: sequence folder listed in session.json is missing")
    meta = SequenceMeta.from_json(name, _read_json(d / "sequence.json"), d / "sequence.json")
    log = MarkerLog.from_json(_read_json(d / "marker_log.json"), d / "marker_log.json")
    cameras, recordings = {}, {}
    if layout == "mkv":
        recordings = _read_recordings(d, name)
    else:
        cameras = {t: _read_camera_folder(d, name, t) for t in CAMERA_TOKENS}
    pts = _read_pad_log(d)
    return RawSequence(name, d, meta, log, cameras, pts, recordings)


def _read_recordings(d: Path, name: str) -> dict[str, K4aRecording]:
    out = {}
    known = {recording_path(d, t).name for t in CAMERA_TOKENS}
    stray = sorted(p.name for p in d.glob("cam-*.mkv") if p.name not in known)
    if stray:
        raise RawSessionError(f"{d / stray[0]}: not a camera of the rig (cameras: {', '.join(CAMERA_TOKENS)})")
    for t in CAMERA_TOKENS:
        p = recording_path(d, t)
        if (d / f"cam-{t}").is_dir():
            raise RawSessionError(f"{d / f'cam-{t}'}: a frame folder in an MKV session (camera {t!r} is {p.name})")
        if not p.is_file():
            raise RawSessionError(f"{p}: recording of camera {t!r} is missing from sequence {name!r}")
        try:
            out[t] = K4aRecording(p)
        except K4aError as exc:
            raise RawSessionError(str(exc)) from None
    return out


def _read_camera_folder(d: Path, name: str, t: str) -> RawCameraStream:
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
    return stream


def _read_pad_log(d: Path) -> np.ndarray:
    """The Sensel pad log of a sequence (docs/raw-session.md, "The pad log"):
    validates pressure/timestamps.csv and pressure/force.npy's header; returns
    the (M,) int64 OS timestamps."""
    ptable = d / "pressure" / "timestamps.csv"
    pframe, pts = _read_table(ptable, ("frame", "os_timestamp_us"))
    if not np.array_equal(pframe, np.arange(len(pframe))):
        raise RawSessionError(f"{ptable}: column 'frame' must be 0, 1, 2, ...")
    _check_monotonic(pts, ptable, "os_timestamp_us")
    fpath = d / "pressure" / "force.npy"
    shape, dtype = _npy_header(fpath)
    if len(shape) != 3 or shape[1:] != (GRID_ROWS, GRID_COLS):
        raise RawSessionError(f"{fpath}: pad grid must be (N, {GRID_ROWS}, {GRID_COLS}), got {shape} (the Sensel "
                              f"Morph's {GRID_ROWS} rows x {GRID_COLS} columns, row-major)")
    if dtype != np.float32:
        raise RawSessionError(f"{fpath}: pad grid must be float32 counts, got {dtype}")
    if shape[0] != len(pts):
        raise RawSessionError(f"{fpath}: {shape[0]} pad frames but {ptable.name} has {len(pts)} rows")
    return pts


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
            how = "runs backwards" if ts[i + 1] < ts[i] else "repeats a timestamp"
            raise RawSessionError(f"{path}: {column} not strictly increasing at frame {i + 1} "
                                  f"({ts[i]} -> {ts[i + 1]}: {how})")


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


def jpeg_size(data: bytes, where: str) -> tuple[int, int]:
    """(H, W) from a JPEG's SOF marker segment, without decoding."""
    i = 2
    if data[:2] != b"\xff\xd8":
        raise ValueError(f"{where}: not a JPEG (no SOI marker)")
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise ValueError(f"{where}: malformed JPEG marker segment at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        length = (data[i + 2] << 8) | data[i + 3]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > len(data):
                break
            return (data[i + 5] << 8) | data[i + 6], (data[i + 7] << 8) | data[i + 8]
        if marker == 0xDA:
            break
        i += 2 + length
    raise ValueError(f"{where}: JPEG has no frame header (SOF) before its scan")


__all__ = [
    "COMPLETE_MARKER", "FORMAT", "LAYOUTS", "MarkerLog", "RawCameraStream", "RawSequence", "RawSession",
    "RawSessionError", "SequenceMeta", "hash_files",
    "jpeg_size", "read_raw_session", "recording_path",
]
