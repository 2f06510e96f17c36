"""The little of EBML (Matroska's container format) the platform reads itself:
variable-length integers and the top-level elements of a segment, to tell a
whole recording from a truncated one and to patch a written file's header
(`egopressure.io.k4a_writer`). Decoding is PyAV's."""

from __future__ import annotations

from pathlib import Path

EBML_ID, SEGMENT_ID, INFO_ID, TAGS_ID = 0x1A45DFA3, 0x18538067, 0x1549A966, 0x1254C367
UNKNOWN_SIZE = {(1 << (7 * n)) - 1 for n in range(1, 9)}


def read_vint(buf: bytes, i: int, keep_marker: bool = False) -> tuple[int, int]:
    """An EBML variable-length integer at buf[i]: (value, length in bytes)."""
    first = buf[i]
    n, mask = 1, 0x80
    while n <= 8 and not first & mask:
        n, mask = n + 1, mask >> 1
    if n > 8 or i + n > len(buf):
        raise ValueError("bad EBML variable-length integer")
    v = first if keep_marker else first & (mask - 1)
    for k in range(1, n):
        v = (v << 8) | buf[i + k]
    return v, n


def top_level_elements(path: Path) -> tuple[int, int, list[tuple[int, int, int, int]]]:
    """(segment data offset, segment size, [(id, element offset, data offset, size)]) of a Matroska file."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(64)
        i = 0
        eid, n = read_vint(head, i, True)
        if eid != EBML_ID:
            raise ValueError("no EBML header")
        i += n
        sz, n = read_vint(head, i)
        i += n + sz
        f.seek(i)
        head = f.read(16)
        eid, n = read_vint(head, 0, True)
        if eid != SEGMENT_ID:
            raise ValueError("no Matroska segment after the EBML header")
        seg_size, m = read_vint(head, n)
        start = i + n + m
        if seg_size in UNKNOWN_SIZE:
            return start, -1, []
        elements, pos, end = [], start, min(start + seg_size, size)
        while pos < end:
            f.seek(pos)
            h = f.read(16)
            if len(h) < 2:
                break
            eid, n = read_vint(h, 0, True)
            sz, m = read_vint(h, n)
            elements.append((eid, pos, pos + n + m, sz))
            pos += n + m + sz
        return start, seg_size, elements


__all__ = ["EBML_ID", "INFO_ID", "SEGMENT_ID", "TAGS_ID", "UNKNOWN_SIZE", "read_vint", "top_level_elements"]
