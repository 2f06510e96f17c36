"""Writing Azure Kinect recordings (k4arecorder MKV), on PyAV; the reader is
`egopressure.io.k4a`.

`K4aRecordingWriter` writes k4arecorder's layout of tracks, tags and
attachment with PyAV. ffmpeg's Matroska muxer stores timestamps in ms; k4arecorder
in µs (TimecodeScale 1000 ns). The writer hands the muxer µs as if they were
ms and sets TimecodeScale to 1000 ns when the file is closed (the DURATION
tags are rewritten to match), so every timestamp is exact to the µs. ffmpeg
names the colour track's codec V_MJPEG and the depth/IR ones V_UNCOMPRESSED
(FourCC b16g) where k4arecorder writes V_MS/VFW/FOURCC: PyAV/ffmpeg (and this
reader) read both alike; the SDK's own playback reads only the latter.
"""

from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from egopressure.io.ebml import INFO_ID, TAGS_ID, read_vint, top_level_elements
from egopressure.io.k4a import CALIBRATION_ATTACHMENT, K4aDeviceConfig


class K4aRecordingWriter:
    """Writes one k4arecorder-layout MKV: tracks COLOR (MJPG), DEPTH and IR
    (b16g), attachment calibration.json, the K4A_* tags of `device`.

    `color_size`, `depth_size`: (W, H) of the tracks; `calibration_json`: the
    factory calibration. Call `write_capture` per capture in time order, then
    `close()`. The file appears under `path` only when closed (written as
    `<path>.part` and renamed)."""

    def __init__(self, path: str | os.PathLike, device: K4aDeviceConfig, color_size: tuple[int, int],
                 depth_size: tuple[int, int], calibration_json: dict, fps: int = 30):
        import av

        self.path = Path(path)
        self.device = device
        self.tmp = self.path.with_name(self.path.name + ".part")
        self.depth_size = (int(depth_size[0]), int(depth_size[1]))
        self._start_ns: int | None = None
        self._last_us: int | None = None
        # bitexact: no random UIDs or version strings (same input, same bytes); no CRCs (patched on close)
        self.container = av.open(str(self.tmp), "w", format="matroska",
                                 options={"write_crc32": "0", "strict": "unofficial", "fflags": "+bitexact"})
        c = self.container
        c.metadata["title"] = "Azure Kinect"
        streams = {}
        for i, (name, codec, (w, h)) in enumerate((("COLOR", "mjpeg", color_size), ("DEPTH", "rawvideo", depth_size),
                                                   ("IR", "rawvideo", depth_size))):
            s = c.add_stream(codec, rate=fps)
            s.width, s.height = int(w), int(h)
            s.time_base = Fraction(1, 1000)
            if codec == "rawvideo":
                s.pix_fmt = "gray16be"
                s.codec_context.codec_tag = "b16g"
            else:
                s.pix_fmt = "yuvj422p"
            s.metadata["title"] = name
            s.metadata[f"K4A_{name}_TRACK"] = str(i + 1)  # bitexact muxing: TrackUID = track number
            mode = {"COLOR": device.color_mode, "DEPTH": device.depth_mode, "IR": device.ir_mode}[name]
            s.metadata[f"K4A_{name}_MODE"] = mode
            streams[name] = s
        self.streams = streams
        att = c.add_attachment(CALIBRATION_ATTACHMENT, "application/octet-stream",
                               json.dumps(calibration_json, separators=(",", ":")).encode("utf-8"))
        att.metadata["K4A_CALIBRATION_FILE"] = CALIBRATION_ATTACHMENT

    def write_capture(self, color_jpeg: bytes | None, depth: np.ndarray | None, ir: np.ndarray | None,
                      depth_timestamp_us: int, color_timestamp_us: int | None = None) -> None:
        """One capture: JPEG bytes, depth (H, W) uint16 mm, IR (H, W) uint16;
        device times in µs (colour defaults to depth - the depth delay). None
        for the colour, or for depth and IR, writes an incomplete capture (as
        a device delivers when it drops an image)."""
        import av

        td = int(depth_timestamp_us)
        tc = td - self.device.depth_delay_us if color_timestamp_us is None else int(color_timestamp_us)
        w, h = self.depth_size
        if (depth is None) != (ir is None):
            raise ValueError(f"{self.path}: depth and IR come together (both given or both None)")
        for name, img in (("DEPTH", depth), ("IR", ir)):
            if img is not None and (np.asarray(img).dtype != np.uint16 or np.asarray(img).shape != (h, w)):
                raise ValueError(f"{self.path}: {name} image must be uint16 ({h}, {w}), got "
                                 f"{np.asarray(img).dtype} {np.asarray(img).shape}")
        blocks = []
        if color_jpeg is not None:
            blocks.append(("COLOR", bytes(color_jpeg), tc))
        if depth is not None:
            blocks += [("DEPTH", np.asarray(depth).astype(">u2").tobytes(), td),
                       ("IR", np.asarray(ir).astype(">u2").tobytes(), td)]
        if not blocks:
            return
        first = min(b[2] for b in blocks)
        if self._last_us is not None and first <= self._last_us:
            raise ValueError(f"{self.path}: captures must be written in time order ({first} after "
                             f"{self._last_us} µs)")
        if self._start_ns is None:  # k4arecorder: the device time of the first block
            self._start_ns = first * 1000
            for k, v in self.device.tags(self._start_ns).items():
                self.container.metadata[k] = v
        self._last_us = max(b[2] for b in blocks)
        start_us = self._start_ns // 1000
        for name, data, ts in blocks:
            p = av.Packet(data)
            p.stream = self.streams[name]
            p.time_base = Fraction(1, 1000)  # µs handed over as ms: see the module docstring
            p.pts = p.dts = ts - start_us
            p.is_keyframe = True
            self.container.mux(p)

    def close(self) -> Path:
        """Finish the file and publish it under `path`."""
        self.container.close()
        _set_timestamps_to_us(self.tmp)
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drop a half-written file."""
        try:
            self.container.close()
        except Exception:  # noqa: BLE001 - the file is being thrown away
            pass
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> "K4aRecordingWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _set_timestamps_to_us(path: Path) -> None:
    """TimecodeScale 1 ms -> 1 µs (ffmpeg wrote µs values as ms), and the
    DURATION tags (strings HH:MM:SS.nnnnnnnnn) divided by 1000 to match."""
    _, _, elements = top_level_elements(path)
    with open(path, "r+b") as f:
        for eid, _, data, size in elements:
            if eid not in (INFO_ID, TAGS_ID):
                continue
            f.seek(data)
            buf = bytearray(f.read(size))
            if eid == INFO_ID:
                pat = b"\x2a\xd7\xb1\x83\x0f\x42\x40"  # TimecodeScale, 3 bytes, 1000000
                i = buf.find(pat)
                if i < 0 or buf.find(pat, i + 1) >= 0:
                    raise RuntimeError(f"{path}: ffmpeg's TimecodeScale element not found where expected")
                buf[i + 4:i + 7] = b"\x00\x03\xe8"  # 1000 ns, same length
            else:
                pat = b"\x45\xa3\x88DURATION\x44\x87"  # TagName "DURATION", then TagString
                i = buf.find(pat)
                while i >= 0:
                    j = i + len(pat)
                    n, m = read_vint(bytes(buf), j)
                    s = bytes(buf[j + m:j + m + n])
                    text = s.rstrip(b"\0").decode("ascii")
                    hh, mm, rest = text.split(":")
                    sec, frac = rest.split(".")
                    ns = ((int(hh) * 60 + int(mm)) * 60 + int(sec)) * 10**9 + int(frac.ljust(9, "0")[:9])
                    us_ns = ns // 1000
                    new = (f"{us_ns // 3_600_000_000_000:02d}:{us_ns // 60_000_000_000 % 60:02d}:"
                           f"{us_ns // 10**9 % 60:02d}.{us_ns % 10**9:09d}").encode("ascii")
                    buf[j + m:j + m + n] = new.ljust(n, b"\0")[:n]
                    i = buf.find(pat, j)
            f.seek(data)
            f.write(bytes(buf))


__all__ = ["K4aRecordingWriter"]
