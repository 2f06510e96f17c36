"""`write_contact_sheet`: one PNG showing a session at a glance.

One row per (sequence, chosen trigger pulse): the eight colour images (the
head-mounted camera first, then 1..7), the head-mounted camera's IR image
(markers as bright dots) and the pad's pressure frame (kPa, inferno colour
map, 0 .. 60 kPa). Frames are chosen per sequence at the largest total
force (the strongest press) and ~0.4 s before it; without ground truth, at
the middle of the sequence and a third in. A camera that dropped the chosen
exposure shows a black "dropped" tile.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from egopressure.io.raw import read_raw_session
from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.rig.pad import counts_to_kpa
from egopressure.synth.groundtruth import groundtruth_dir, load_groundtruth

TILE_W = 320
"""Width of one tile, pixels (tiles keep the 16:9 colour aspect)."""
KPA_RANGE = 60.0


def _tile(img: np.ndarray | None, label: str, h: int, w: int) -> np.ndarray:
    if img is None:
        t = np.zeros((h, w, 3), np.uint8)
        cv2.putText(t, "dropped", (w // 2 - 40, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (200, 200, 200), 1, cv2.LINE_AA)
    else:
        t = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        if t.ndim == 2:
            t = cv2.cvtColor(t, cv2.COLOR_GRAY2BGR)
    cv2.putText(t, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(t, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return t


def _pressure_tile(kpa: np.ndarray, h: int, w: int) -> np.ndarray:
    v = np.clip(kpa / KPA_RANGE * 255.0, 0, 255).astype(np.uint8)
    img = cv2.applyColorMap(v, cv2.COLORMAP_INFERNO)
    scale = min(w / img.shape[1], h / img.shape[0])
    img = cv2.resize(img, (int(img.shape[1] * scale), int(img.shape[0] * scale)), interpolation=cv2.INTER_NEAREST)
    out = np.zeros((h, w, 3), np.uint8)
    y0, x0 = (h - img.shape[0]) // 2, (w - img.shape[1]) // 2
    out[y0:y0 + img.shape[0], x0:x0 + img.shape[1]] = img
    return out


def write_contact_sheet(session_dir: str | os.PathLike, out_png: str | os.PathLike, frames_per_sequence: int = 2,
                        tile_width: int = TILE_W) -> Path:
    """Write the contact sheet of a (simulated) raw session to `out_png`; returns its path."""
    session = read_raw_session(session_dir)
    have_gt = groundtruth_dir(session_dir).is_dir()
    th = int(round(tile_width * 9 / 16))
    rows = []
    for name, seq in session.sequences.items():
        force = seq.load_force()
        gt = load_groundtruth(session_dir, name) if have_gt else None
        if gt is not None:
            K = gt.n_frames
            f = gt.timeline["force_n"]
            first = max(int(c.trigger_index[0]) for c in gt.cameras.values())  # after every start drop
            k_main = int(np.argmax(f)) if f.max() > 0 else (first + K) // 2
            picks = [k_main] + [int(round(first + (k_main - first) * i / frames_per_sequence))
                                for i in range(frames_per_sequence - 1, 0, -1)]
        else:
            K = min(c.n_frames for c in seq.cameras.values())
            picks = [K // 2] + [K // 3] * (frames_per_sequence - 1)
        for k in sorted(set(picks)):
            tiles = []
            for t in CAMERA_TOKENS:
                cam = seq.cameras[t]
                row = gt.cameras[t].row_of_trigger(k) if gt is not None else min(k, cam.n_frames - 1)
                img = None if row is None else cv2.imread(str(cam.path("color", row)), cv2.IMREAD_COLOR)
                tiles.append(_tile(img, f"cam {t}", th, tile_width))
            cam = seq.cameras["d"]
            row = gt.cameras["d"].row_of_trigger(k) if gt is not None else min(k, cam.n_frames - 1)
            ir = None
            if row is not None:
                raw = cv2.imread(str(cam.path("ir", row)), cv2.IMREAD_UNCHANGED).astype(np.float32)
                ir = np.clip(np.sqrt(raw / 65535.0) * 255.0 * 1.6, 0, 255).astype(np.uint8)
            tiles.append(_tile(ir, "cam d IR", th, tile_width))
            j = int(gt.timeline["pad_frame"][k]) if gt is not None else min(len(force) - 1, 4 * k)
            kpa = counts_to_kpa(force[j])
            tiles.append(_tile(_pressure_tile(kpa, th, tile_width), f"pad {j}: max {kpa.max():.0f} kPa", th,
                               tile_width))
            strip = np.hstack(tiles)
            label = np.zeros((22, strip.shape[1], 3), np.uint8)
            cv2.putText(label, f"{name}  trigger {k}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                        cv2.LINE_AA)
            rows.append(np.vstack([label, strip]))
    sheet = np.vstack(rows)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), sheet):
        raise OSError(f"{out}: could not write the contact sheet")
    return out


__all__ = ["write_contact_sheet"]
