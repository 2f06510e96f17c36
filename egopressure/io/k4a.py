"""Azure Kinect recordings (k4arecorder MKV): the reader, on PyAV (the writer:
`egopressure.io.k4a_writer`).

Facts from the Azure Kinect SDK (src/record/, FORMATS.md "Azure Kinect
recordings"):

- tracks `COLOR` (MJPG here; the SDK also records NV12/YUY2/BGRA), `DEPTH` and
  `IR` (FourCC `b16g`: 16-bit big-endian; depth in mm, 0 = invalid), `IMU`
  (ignored); attachment `calibration.json` (the factory calibration, tag
  `K4A_CALIBRATION_FILE`);
- tags `K4A_COLOR_MODE`, `K4A_DEPTH_MODE`, `K4A_IR_MODE` (per track),
  `K4A_START_OFFSET_NS`, `K4A_DEPTH_DELAY_NS`, `K4A_WIRED_SYNC_MODE`,
  `K4A_SUBORDINATE_DELAY_NS`, `K4A_DEVICE_SERIAL_NUMBER` (container);
- device timestamp of a block (µs) = block timestamp / 1000 (ns -> µs) +
  K4A_START_OFFSET_NS / 1000. A capture groups the colour, depth and IR images
  whose *sync* timestamps agree: the SDK adds K4A_DEPTH_DELAY_NS (the depth
  exposure's delay after the colour one) to the colour timestamps when it is
  positive, and its negation to the depth and IR timestamps when negative.

`K4aRecording` reads a file's header (tracks, tags, calibration) at once and
its captures lazily (`captures()`): colour as the JPEG bytes (decoded only on
`K4aCapture.color()`), depth and IR as native uint16 arrays. The factory
calibration becomes the rig's camera model of the recorded modes through
`egopressure.io.k4a_calibration` (the SDK's mode-specific rules). A track
whose size is the mode's size times s < 1 (the rig simulator's reduced
resolution) gets the mode camera scaled by s (pixel centres kept).
"""

from __future__ import annotations

import json
import os
from collections import deque
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np

from egopressure.io.k4a_calibration import (
    K4aCalibrationError, color_mode_intrinsics, depth_mode_info, depth_mode_intrinsics, depth_to_color,
    parse_color_mode, parse_factory_calibration,
)
from egopressure.io.ebml import top_level_elements
from egopressure.rig.camera import Intrinsics

TRACKS = ("COLOR", "DEPTH", "IR")
"""The tracks the platform reads (IMU is ignored)."""
WIRED_SYNC_MODES = ("STANDALONE", "MASTER", "SUBORDINATE")
CALIBRATION_ATTACHMENT = "calibration.json"
DEFAULT_FPS = 30.0


class K4aError(ValueError):
    """A k4arecorder file this reader cannot use; the message names the file and the track or field."""


@dataclass(frozen=True)
class K4aDeviceConfig:
    """What a recording's tags say about the device and how it recorded.

    - `color_mode` ("MJPG_720P"), `depth_mode` ("NFOV_UNBINNED");
    - `wired_sync_mode`: STANDALONE, MASTER or SUBORDINATE;
    - `subordinate_delay_us`: colour capture after the sync pulse (SUBORDINATE), µs;
    - `depth_delay_us`: depth (and IR) capture after the colour capture, µs;
    - `serial`: K4A_DEVICE_SERIAL_NUMBER.
    """

    color_mode: str
    depth_mode: str
    wired_sync_mode: str = "STANDALONE"
    subordinate_delay_us: int = 0
    depth_delay_us: int = 0
    serial: str = ""

    @property
    def ir_mode(self) -> str:
        return "PASSIVE" if self.depth_mode == "PASSIVE_IR" else "ACTIVE"

    @property
    def ir_exposure_delay_us(self) -> int | None:
        """Delay of the depth/IR exposure after the rig's trigger pulse, µs
        (sync pulse -> colour -> depth); None for a STANDALONE device, which
        is not on the trigger."""
        if self.wired_sync_mode == "STANDALONE":
            return None
        sub = self.subordinate_delay_us if self.wired_sync_mode == "SUBORDINATE" else 0
        return int(sub + self.depth_delay_us)

    def tags(self, start_offset_ns: int) -> dict[str, str]:
        """Container tags as k4arecorder writes them."""
        out = {"K4A_DEPTH_DELAY_NS": str(int(self.depth_delay_us) * 1000),
               "K4A_WIRED_SYNC_MODE": self.wired_sync_mode}
        if self.wired_sync_mode == "SUBORDINATE":
            out["K4A_SUBORDINATE_DELAY_NS"] = str(int(self.subordinate_delay_us) * 1000)
        if self.serial:
            out["K4A_DEVICE_SERIAL_NUMBER"] = self.serial
        out["K4A_START_OFFSET_NS"] = str(int(start_offset_ns))
        return out


@dataclass(frozen=True)
class K4aTrack:
    """One track: `name` (its Matroska Name), `codec` (ffmpeg's name),
    `fourcc`, `width` x `height` pixels, its `tags`, its stream `index`."""

    name: str
    codec: str
    fourcc: str
    width: int
    height: int
    tags: dict[str, str]
    index: int
    fps: float


@dataclass(frozen=True)
class K4aCapture:
    """One capture (the colour, depth and IR images of one exposure).

    - `color_jpeg`: the MJPG frame as recorded (JPEG bytes, not decoded);
    - `depth` (H, W) uint16 mm (0 = invalid), `ir` (H, W) uint16, the depth sensor's frame;
    - `color_timestamp_us`, `depth_timestamp_us`: device time of each image, µs;
    - `index`: position among the recording's complete captures.
    """

    index: int
    color_jpeg: bytes
    depth: np.ndarray
    ir: np.ndarray
    color_timestamp_us: int
    depth_timestamp_us: int

    @property
    def device_timestamp_us(self) -> int:
        """The capture's device time: that of its depth/IR exposure (the IR
        image is where the sync stage sees the markers), µs."""
        return self.depth_timestamp_us

    def color(self) -> np.ndarray:
        """(H, W, 3) uint8 BGR, decoded now."""
        import cv2

        img = cv2.imdecode(np.frombuffer(self.color_jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise K4aError(f"capture {self.index}: colour frame is not a decodable JPEG")
        return img


@dataclass
class CaptureStats:
    """Filled by `K4aRecording.captures`: images that found no partner in a capture."""

    captures: int = 0
    incomplete: dict[str, int] = field(default_factory=lambda: {t: 0 for t in TRACKS})


class K4aRecording:
    """A k4arecorder MKV file: header at construction, captures on demand.

    Attributes: `path`; `tags` (container tags); `tracks` (name -> K4aTrack);
    `device` (K4aDeviceConfig); `start_offset_ns`; `calibration_json` (the
    factory calibration); `color_intrinsics`, `depth_intrinsics` (the rig's
    camera model of the recorded modes, pixels; IR shares the depth one);
    `depth_to_color` (4, 4), depth sensor -> colour camera, metres.
    Raises `K4aError` naming the file on anything the platform cannot use."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        check_complete_file(self.path)
        import av

        try:
            container = av.open(str(self.path))
        except (av.FFmpegError, OSError, EOFError) as exc:
            raise K4aError(f"{self.path}: not a readable Matroska file ({exc})") from None
        with container:
            self.tags = {str(k): str(v) for k, v in container.metadata.items()}
            tracks, attachments = {}, {}
            for s in container.streams:
                if s.type == "attachment":
                    attachments[str(s.name)] = (bytes(s.data), {str(k): str(v) for k, v in s.metadata.items()})
                    continue
                name = str(s.metadata.get("title", ""))
                if name in TRACKS and s.type == "video":
                    cc = s.codec_context
                    rate = s.average_rate or s.guessed_rate or s.base_rate
                    tracks[name] = K4aTrack(name, cc.name, str(cc.codec_tag or ""), int(cc.width), int(cc.height),
                                            {str(k): str(v) for k, v in s.metadata.items()}, s.index,
                                            float(rate) if rate else DEFAULT_FPS)
        missing = [t for t in TRACKS if t not in tracks]
        if missing:
            have = ", ".join(sorted(tracks)) or "none"
            raise K4aError(f"{self.path}: track {missing[0]!r} is missing (video tracks found: {have}); the platform "
                           f"needs COLOR, DEPTH and IR")
        self.tracks: dict[str, K4aTrack] = tracks
        self.device = self._device_config()
        self.start_offset_ns = self._int_tag("K4A_START_OFFSET_NS", 0)
        self._check_codecs()
        self.calibration_json = self._calibration(attachments)
        self.color_intrinsics, self.depth_intrinsics, self.depth_to_color = self._cameras()

    # -- header --------------------------------------------------------------------

    def _tag(self, name: str, track: str | None = None) -> str | None:
        if track is not None and name in self.tracks[track].tags:
            return self.tracks[track].tags[name]
        return self.tags.get(name)

    def _int_tag(self, name: str, default: int) -> int:
        v = self._tag(name)
        if v is None:
            return default
        try:
            return int(v.strip())
        except ValueError:
            raise K4aError(f"{self.path}: tag {name} must be an integer, got {v!r}") from None

    def _device_config(self) -> K4aDeviceConfig:
        color_mode = self._tag("K4A_COLOR_MODE", "COLOR")
        depth_mode = self._tag("K4A_DEPTH_MODE", "DEPTH")
        for tag, v in (("K4A_COLOR_MODE", color_mode), ("K4A_DEPTH_MODE", depth_mode)):
            if v is None:
                raise K4aError(f"{self.path}: tag {tag} is missing")
        try:
            fmt, _ = parse_color_mode(color_mode)
            depth_mode_info(depth_mode)
        except K4aCalibrationError as exc:
            tag = "K4A_COLOR_MODE" if "colour" in str(exc) else "K4A_DEPTH_MODE"
            raise K4aError(f"{self.path}: tag {tag}: {exc}") from None
        if fmt != "MJPG":
            raise K4aError(f"{self.path}: tag K4A_COLOR_MODE is {color_mode}: the platform stores colour as JPEG; "
                           f"record with an MJPG colour mode")
        if depth_mode == "PASSIVE_IR":
            raise K4aError(f"{self.path}: tag K4A_DEPTH_MODE is PASSIVE_IR: the recording has no depth")
        sync = (self._tag("K4A_WIRED_SYNC_MODE") or "STANDALONE").strip()
        if sync not in WIRED_SYNC_MODES:
            raise K4aError(f"{self.path}: tag K4A_WIRED_SYNC_MODE is {sync!r}, expected one of {WIRED_SYNC_MODES}")
        sub = self._int_tag("K4A_SUBORDINATE_DELAY_NS", 0) if sync == "SUBORDINATE" else 0
        delay = self._int_tag("K4A_DEPTH_DELAY_NS", 0)
        return K4aDeviceConfig(color_mode, depth_mode, sync, _ns_to_us(sub), _ns_to_us(delay),
                               (self._tag("K4A_DEVICE_SERIAL_NUMBER") or "").strip())

    def _check_codecs(self) -> None:
        c = self.tracks["COLOR"]
        if c.codec != "mjpeg":
            raise K4aError(f"{self.path}: track COLOR has codec {c.codec!r} (FourCC {c.fourcc!r}), expected MJPG")
        for name in ("DEPTH", "IR"):
            t = self.tracks[name]
            if t.codec != "rawvideo" or t.fourcc != "b16g":
                raise K4aError(f"{self.path}: track {name} has codec {t.codec!r} FourCC {t.fourcc!r}, expected "
                               f"rawvideo b16g (16-bit big-endian)")
        if (self.tracks["DEPTH"].width, self.tracks["DEPTH"].height) != (self.tracks["IR"].width, self.tracks["IR"].height):
            raise K4aError(f"{self.path}: tracks DEPTH and IR differ in size")

    def _calibration(self, attachments: dict) -> dict:
        name = None
        for fname, (_, tags) in attachments.items():
            if "K4A_CALIBRATION_FILE" in tags:
                name = tags["K4A_CALIBRATION_FILE"]
        name = name or self.tags.get("K4A_CALIBRATION_FILE") or CALIBRATION_ATTACHMENT
        if name not in attachments:
            raise K4aError(f"{self.path}: attachment {name!r} (the factory calibration, tag K4A_CALIBRATION_FILE) "
                           f"is missing")
        try:
            blob = json.loads(attachments[name][0].decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise K4aError(f"{self.path}: attachment {name!r} is not valid JSON ({exc})") from None
        if not isinstance(blob, dict):
            raise K4aError(f"{self.path}: attachment {name!r} must hold a JSON object")
        return blob

    def _cameras(self) -> tuple[Intrinsics, Intrinsics, np.ndarray]:
        where = f"{self.path}: attachment {CALIBRATION_ATTACHMENT!r}"
        try:
            depth_cam, color_cam = parse_factory_calibration(self.calibration_json)
            depth = depth_mode_intrinsics(depth_cam, self.device.depth_mode)
            color = color_mode_intrinsics(color_cam, self.device.color_mode)
        except K4aCalibrationError as exc:
            raise K4aError(f"{where}: {exc}") from None
        color = self._fit_track(color, "COLOR", self.device.color_mode)
        depth = self._fit_track(depth, "DEPTH", self.device.depth_mode)
        return color, depth, depth_to_color(depth_cam, color_cam)

    def _fit_track(self, intr: Intrinsics, track: str, mode: str) -> Intrinsics:
        t = self.tracks[track]
        if (t.width, t.height) == (intr.width, intr.height):
            return intr
        # A down-scaled recording (the rig simulator): same aspect, scale s = w / W.
        if t.width * intr.height == t.height * intr.width and t.width < intr.width:
            out = intr.scaled(t.width / intr.width)
            if (out.width, out.height) == (t.width, t.height):
                return out
        raise K4aError(f"{self.path}: track {track} is {t.width} x {t.height}, but mode {mode} records "
                       f"{intr.width} x {intr.height} (and this is not a uniform down-scale of it)")

    # -- captures ------------------------------------------------------------------

    @property
    def color_size(self) -> tuple[int, int]:
        """(H, W) of the colour track."""
        return self.tracks["COLOR"].height, self.tracks["COLOR"].width

    @property
    def depth_size(self) -> tuple[int, int]:
        """(H, W) of the depth and IR tracks."""
        return self.tracks["DEPTH"].height, self.tracks["DEPTH"].width

    def captures(self, stats: CaptureStats | None = None) -> Iterator[K4aCapture]:
        """The recording's complete captures in time order. Images without a
        partner (a capture the device delivered incomplete) are skipped and
        counted in `stats`; a block of the wrong size, or a track whose
        timestamps do not increase, raises `K4aError`."""
        import av

        stats = stats if stats is not None else CaptureStats()
        delay_ns = self.device.depth_delay_us * 1000
        sync_delay_us = {"COLOR": max(delay_ns, 0) // 1000, "DEPTH": max(-delay_ns, 0) // 1000,
                         "IR": max(-delay_ns, 0) // 1000}
        window_us = 0.5e6 / max(self.tracks["COLOR"].fps, 1.0)
        offset_us = _ns_to_us(self.start_offset_ns)
        hd, wd = self.depth_size
        queues: dict[str, deque] = {t: deque() for t in TRACKS}
        last: dict[str, int] = {}
        by_index = {self.tracks[t].index: t for t in TRACKS}
        try:
            container = av.open(str(self.path))
        except (av.FFmpegError, OSError) as exc:
            raise K4aError(f"{self.path}: cannot open ({exc})") from None
        with container:
            streams = [s for s in container.streams if s.index in by_index]
            try:
                for pkt in container.demux(streams):
                    if pkt.pts is None or pkt.size == 0:
                        continue
                    name = by_index[pkt.stream.index]
                    ts_us = int(Fraction(pkt.pts) * pkt.stream.time_base * 1_000_000) + offset_us
                    if name in last and ts_us <= last[name]:
                        raise K4aError(f"{self.path}: track {name}: timestamps not increasing "
                                       f"({last[name]} -> {ts_us} µs)")
                    last[name] = ts_us
                    data = bytes(pkt)
                    if name != "COLOR" and len(data) != hd * wd * 2:
                        raise K4aError(f"{self.path}: track {name}: block at {ts_us} µs holds {len(data)} bytes, "
                                       f"expected {wd} x {hd} x 2 (truncated?)")
                    queues[name].append((ts_us + sync_delay_us[name], ts_us, data))
                    yield from self._match(queues, window_us, stats, final=False)
            except av.FFmpegError as exc:
                raise K4aError(f"{self.path}: demuxing failed ({exc})") from None
        yield from self._match(queues, window_us, stats, final=True)

    def _match(self, queues: dict[str, deque], window_us: float, stats: CaptureStats, final: bool):
        hd, wd = self.depth_size
        while any(queues.values()):
            if not all(queues.values()):
                if not final:
                    return
                for t in TRACKS:  # the end: what is left found no partner
                    stats.incomplete[t] += len(queues[t])
                    queues[t].clear()
                return
            ref = min(q[0][0] for q in queues.values())
            if all(q[0][0] - ref <= window_us for q in queues.values()):
                (_, tc, jpg), (_, td, d), (_, _, ir) = (queues[t].popleft() for t in TRACKS)
                yield K4aCapture(stats.captures, jpg,
                                 np.frombuffer(d, ">u2").astype(np.uint16).reshape(hd, wd),
                                 np.frombuffer(ir, ">u2").astype(np.uint16).reshape(hd, wd), tc, td)
                stats.captures += 1
            else:
                for t in TRACKS:  # the earliest image(s) have no partner within the window
                    if queues[t][0][0] == ref:
                        queues[t].popleft()
                        stats.incomplete[t] += 1


def _ns_to_us(ns: int) -> int:
    """ns -> µs truncated toward zero (the SDK's integer division)."""
    return int(ns // 1000) if ns >= 0 else -int((-ns) // 1000)


# -- file integrity ----------------------------------------------------------------------


def check_complete_file(path: Path) -> None:
    """Raise `K4aError` unless `path` is a whole Matroska file: its segment
    declares a size and the file holds all of it (a truncated copy, or a
    recording whose recorder died before closing it, fails here)."""
    if not path.is_file():
        raise K4aError(f"{path}: recording is missing")
    try:
        start, seg_size, elements = top_level_elements(path)
    except (ValueError, IndexError, OSError) as exc:
        raise K4aError(f"{path}: not a Matroska file ({exc})") from None
    if seg_size < 0:
        raise K4aError(f"{path}: the Matroska segment has no size: the recording was not closed (recorder stopped?)")
    size = path.stat().st_size
    if start + seg_size > size or (elements and elements[-1][2] + elements[-1][3] > size):
        raise K4aError(f"{path}: truncated: the file has {size} bytes, its Matroska segment declares "
                       f"{start + seg_size}")


__all__ = [
    "CALIBRATION_ATTACHMENT", "CaptureStats", "K4aCapture", "K4aDeviceConfig", "K4aError", "K4aRecording",
    "K4aTrack", "TRACKS", "WIRED_SYNC_MODES", "check_complete_file",
]
