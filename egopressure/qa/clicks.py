"""Manual nail-tip clicks (paper, supplementary "Manual Annotation and
Inspection"): the in-memory `ManualClicks`, its click files and the
simulated annotator.

Annotators click the visible nail tips in the colour images of a sequence's
cameras (file format: docs/manual-annotations.md).

- `read_clicks(path)` -> `ManualClicks` (CSV or JSON; errors name file, line, field);
- `write_clicks(clicks, path)` (CSV);
- `simulate_clicks(session_dir, sequence, noise_px, seed)`: clicks of a
  simulated session from its ground truth, with visibility (in the image, in
  the hand mask, no mesh triangle between the camera and the tip) and click
  noise (Gaussian jitter, missed tips, a few gross mistakes).

Triangulating the clicks: `egopressure.qa.tip_triangulation`; evaluating an
annotation against them: `egopressure.qa.manual`.

Units: pixels of the stored colour image (distorted, OpenCV convention:
centre of pixel (0, 0) at (0, 0)); world metres.
"""

from __future__ import annotations

import csv
import io
import json
import os
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN, STATIC_TOKENS, project_points

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")
"""Finger names of the click file, in the order of the tips."""
TIP_KEYPOINTS: tuple[int, ...] = (4, 8, 12, 16, 20)
"""Release keypoint index of each finger's tip (FORMATS.md)."""
CLICK_COLUMNS: tuple[str, ...] = ("sequence", "frame", "camera", "finger", "u", "v")
"""Required columns of a click file."""
OPTIONAL_COLUMNS: tuple[str, ...] = ("annotator",)


class ClickFileError(ValueError):
    """A click file (or a click against the sequence it names) is invalid; the
    message starts with `<file>:<line>:` and names the field."""


@dataclass(frozen=True)
class ManualClicks:
    """N manual 2D nail-tip clicks (one parser per format produces this).

    sequence (N,) str; frame (N,) int64 timeline index (the sync stage's);
    camera (N,) str token ("d", "1".."7"); finger (N,) int64 index into
    FINGERS; uv (N, 2) float64 distorted colour pixels; annotator (N,) str;
    line (N,) int64 line (CSV) or entry number (JSON, from 1) in `source`."""

    sequence: np.ndarray
    frame: np.ndarray
    camera: np.ndarray
    finger: np.ndarray
    uv: np.ndarray
    annotator: np.ndarray
    line: np.ndarray
    source: str = "<memory>"

    def __len__(self) -> int:
        return len(self.frame)

    def select(self, mask: np.ndarray) -> "ManualClicks":
        m = np.asarray(mask)
        return ManualClicks(self.sequence[m], self.frame[m], self.camera[m], self.finger[m], self.uv[m],
                            self.annotator[m], self.line[m], self.source)

    def for_sequence(self, name: str, session: str = "") -> "ManualClicks":
        """The clicks of sequence `name`: those that name it bare, and, given
        its `session`, those that name it `<session>/<name>`."""
        mask = self.sequence == name
        if session:
            mask |= self.sequence == f"{session}/{name}"
        return self.select(mask)

    @property
    def sequences(self) -> list[str]:
        return sorted(set(self.sequence.tolist()))

    def where(self, i: int) -> str:
        """`<file>:<line>` of click i (for error messages)."""
        return f"{self.source}:{int(self.line[i])}"

    @staticmethod
    def from_rows(rows: Sequence[Mapping], source: str = "<memory>", lines: Sequence[int] | None = None) -> "ManualClicks":
        """Validate rows (dicts with the CLICK_COLUMNS, values as str or numbers)."""
        return _validate(rows, source, list(lines) if lines is not None else list(range(1, len(rows) + 1)))


def raise_click_error(source: str, line: int, msg: str) -> None:
    """Raise a ClickFileError at `<source>:<line>`."""
    raise ClickFileError(f"{source}:{line}: {msg}")


def _validate(rows: Sequence[Mapping], source: str, lines: list[int]) -> ManualClicks:
    seq, frame, cam, fing, uv, ann = [], [], [], [], [], []
    seen: dict[tuple, int] = {}
    for row, ln in zip(rows, lines):
        missing = [c for c in CLICK_COLUMNS if row.get(c) is None or str(row.get(c)).strip() == ""]
        if missing:
            raise_click_error(source, ln, f"field {missing[0]!r} is empty or missing")
        s = str(row["sequence"]).strip()
        try:
            fv = float(str(row["frame"]).strip())
            if not fv.is_integer():
                raise ValueError
            f = int(fv)
        except ValueError:
            raise_click_error(source, ln, f"field 'frame': expected an integer timeline index, got {row['frame']!r}")
        if f < 0:
            raise_click_error(source, ln, f"field 'frame': must be >= 0, got {f}")
        c = str(row["camera"]).strip()
        if c.startswith("cam-"):
            c = c[4:]
        if c not in CAMERA_TOKENS:
            hint = " (the head-mounted camera's token is 'd', not '0')" if c == "0" else ""
            raise_click_error(source, ln,
                              f"field 'camera': expected one of {', '.join(CAMERA_TOKENS)}, "
                              f"got {row['camera']!r}{hint}")
        name = str(row["finger"]).strip().lower()
        if name not in FINGERS:
            raise_click_error(source, ln,
                              f"field 'finger': expected one of {', '.join(FINGERS)}, got {row['finger']!r}")
        p = []
        for k in ("u", "v"):
            try:
                x = float(str(row[k]).strip())
            except ValueError:
                raise_click_error(source, ln, f"field {k!r}: expected a number of pixels, got {row[k]!r}")
            if not np.isfinite(x) or x < -0.5:
                raise_click_error(source, ln, f"field {k!r}: must be a finite pixel coordinate >= -0.5, got {row[k]!r}")
            p.append(x)
        a = str(row.get("annotator") or "").strip()
        key = (s, f, c, name, a)
        if key in seen:
            raise_click_error(source, ln, f"duplicate click of {name} in camera {c} at frame {f} by annotator {a!r} "
                              f"(first at line {seen[key]})")
        seen[key] = ln
        seq.append(s), frame.append(f), cam.append(c), fing.append(FINGERS.index(name)), uv.append(p), ann.append(a)
    return ManualClicks(np.asarray(seq, dtype=object), np.asarray(frame, np.int64), np.asarray(cam, dtype=object),
                        np.asarray(fing, np.int64), np.asarray(uv, np.float64).reshape(-1, 2),
                        np.asarray(ann, dtype=object), np.asarray(lines, np.int64), source)


def read_clicks(path: str | os.PathLike) -> ManualClicks:
    """Read a click file: CSV (header row with CLICK_COLUMNS [+ annotator];
    blank lines and lines starting with '#' skipped) or JSON ({"clicks":
    [{column: value}, ...]} or a list of such objects). Raises
    ClickFileError naming the file, line (CSV) / entry (JSON) and field."""
    path = Path(path)
    src = str(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise ClickFileError(f"{src}: cannot read: {exc.strerror or exc}") from None
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ClickFileError(f"{src}:{exc.lineno}: not valid JSON: {exc.msg}") from None
        rows = doc.get("clicks") if isinstance(doc, dict) else doc
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise ClickFileError(f"{src}: expected {{\"clicks\": [{{...}}, ...]}} or a list of click objects")
        for i, r in enumerate(rows, 1):
            extra = sorted(set(r) - set(CLICK_COLUMNS) - set(OPTIONAL_COLUMNS))
            if extra:
                raise_click_error(src, i,
                                  f"unknown field {extra[0]!r} (fields: {', '.join(CLICK_COLUMNS + OPTIONAL_COLUMNS)})")
        return _validate(rows, src, list(range(1, len(rows) + 1)))
    lines = [(i, ln) for i, ln in enumerate(text.splitlines(), 1) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ClickFileError(f"{src}:1: empty click file (expected a header: {','.join(CLICK_COLUMNS)}[,annotator])")
    reader = csv.reader(io.StringIO("\n".join(ln for _, ln in lines)))
    records = list(reader)
    header = [h.strip().lower() for h in records[0]]
    hline = lines[0][0]
    for c in CLICK_COLUMNS:
        if c not in header:
            raise_click_error(src, hline,
                              f"header: column {c!r} is missing (columns: {','.join(CLICK_COLUMNS)}[,annotator])")
    for h in header:
        if h not in CLICK_COLUMNS + OPTIONAL_COLUMNS:
            raise_click_error(src, hline, f"header: unknown column {h!r}")
    rows, rlines = [], []
    for (ln, _), rec in zip(lines[1:], records[1:]):
        if len(rec) != len(header):
            raise_click_error(src, ln, f"expected {len(header)} fields ({','.join(header)}), got {len(rec)}")
        rows.append(dict(zip(header, rec)))
        rlines.append(ln)
    return _validate(rows, src, rlines)


def write_clicks(clicks: ManualClicks, path: str | os.PathLike) -> Path:
    """Write clicks as the CSV of docs/manual-annotations.md (u, v with 3 decimals)."""
    path = Path(path)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(CLICK_COLUMNS + OPTIONAL_COLUMNS)
        for i in range(len(clicks)):
            w.writerow([clicks.sequence[i], int(clicks.frame[i]), clicks.camera[i], FINGERS[clicks.finger[i]],
                        f"{clicks.uv[i, 0]:.3f}", f"{clicks.uv[i, 1]:.3f}", clicks.annotator[i]])
    return path


# ------------------------------------------------------------------------------------------ simulated clicks


def _occluded(origin: np.ndarray, target: np.ndarray, tris: np.ndarray, tol_m: float) -> bool:
    """Does any triangle (F, 3, 3) cross the segment origin -> target before
    `tol_m` short of the target? (Moller-Trumbore, vectorised.)"""
    d = target - origin
    L = float(np.linalg.norm(d))
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("fi,fi->f", e1, p)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - tris[:, 0]
    u = np.einsum("fi,fi->f", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("fi,fi->f", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < 1.0 - tol_m / L)
    return bool(hit.any())


def tip_visibility(session_dir: str | os.PathLike, sequence: str, views: Sequence[str] = STATIC_TOKENS,
                   occlusion_tol_m: float = 0.003, cap_radius_m: float = 0.008) -> dict:
    """Which ground-truth tips a perfect annotator sees, per pulse and view.

    A tip (the ground-truth keypoint) is visible in a static view's file if
    it projects inside the image, in front of the camera, onto (or within one
    pixel of) the simulator's hand mask, and no triangle of the deformed
    ground-truth mesh lies between the camera centre and the tip (ray cast,
    `occlusion_tol_m` short of the tip). The fingertip's own cap (triangles
    with a vertex within `cap_radius_m` of the tip) does not occlude: the nail
    tip is clicked on the silhouette too, where the ray grazes the cap. Returns {"tips": (K, 5, 3) world m,
    "uv": (K, V, 5, 2) distorted pixels, "visible": (K, V, 5) bool,
    "views": tuple of tokens, "sizes": {token: (width, height)}}.
    Projections use the cameras the images were rendered with
    (`load_rendering_rig`): a person clicks on the images, whatever error the
    session's written calibration has; the triangulation of the clicks then
    uses the written one, as on a real rig."""
    from egopressure.synth import load_groundtruth
    from egopressure.synth.calibration_error import load_rendering_rig

    gt = load_groundtruth(session_dir, sequence)
    calib = load_rendering_rig(session_dir).calibration
    K = gt.n_frames
    # the rendered hand: the fine surface's nail-tip points where the session has one (`true_surface`)
    verts, faces, keypoints = gt.true_surface()
    tips = np.ascontiguousarray(keypoints[:, list(TIP_KEYPOINTS)], dtype=np.float64)
    verts = np.asarray(verts, dtype=np.float64)
    V = len(views)
    uv = np.full((K, V, 5, 2), np.nan)
    vis = np.zeros((K, V, 5), bool)
    for j, tok in enumerate(views):
        if tok == EGO_TOKEN:
            raise ValueError("tip_visibility: static views only")
        cam = calib[tok]
        intr, R, Tc = cam.color, cam.R, cam.T
        C = cam.center
        g = gt.cameras[tok]
        for k in range(K):
            row = g.row_of_trigger(int(gt.timeline["trigger_index"][k]))
            if row is None:
                continue
            p = tips[k]
            z = (p @ R.T + Tc)[:, 2]
            q = project_points(p, R, Tc, intr)
            uv[k, j] = q
            mask = g.mask(row)
            for f in range(5):
                u, v = q[f]
                if z[f] <= 0 or not (-0.5 <= u < intr.width - 0.5 and -0.5 <= v < intr.height - 0.5):
                    continue
                c, r = int(round(u)), int(round(v))
                if not mask[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2].any():
                    continue
                tris = verts[k][faces]
                near = (np.linalg.norm(tris - p[f], axis=-1) < cap_radius_m).any(1)
                vis[k, j, f] = not _occluded(C, p[f], tris[~near], occlusion_tol_m)
    sizes = {tok: (calib[tok].color.width, calib[tok].color.height) for tok in views}
    return {"tips": tips, "uv": uv, "visible": vis, "views": tuple(views), "sizes": sizes}


def simulate_clicks(session_dir: str | os.PathLike, sequence: str, noise_px: float = 1.5, seed: int = 0, *,
                    views: Sequence[str] = STATIC_TOKENS, frames: Sequence[int] | None = None,
                    miss_prob: float = 0.05, outlier_prob: float = 0.03, outlier_px: tuple[float, float] = (6.0, 15.0),
                    annotator: str = "simulated", sync=None, occlusion_tol_m: float = 0.003,
                    cap_radius_m: float = 0.008) -> ManualClicks:
    """Manual nail-tip clicks of a simulated sequence, from its ground truth.

    Every visible tip (`tip_visibility`) of the chosen timeline frames is
    clicked at its true projection plus Gaussian noise of `noise_px` per axis
    (pixels of the stored colour image); an annotator misses a visible tip
    with `miss_prob`, and with `outlier_prob` clicks `outlier_px` (uniform
    range) off in a random direction (a neighbouring nail, a knuckle).
    `frames`: timeline frames to annotate (default all). `sync`: the sync
    stage's StageRef; frames are then its timeline indices (ground-truth
    pulses matched by OS time), else the ground-truth pulse index (as the
    ground-truth sync stand-in). Seeded by (seed, sequence)."""
    from egopressure.qa.metrics import match_timeline
    from egopressure.synth import load_groundtruth

    rng = np.random.default_rng([int(seed), zlib.crc32(sequence.encode())])
    vis = tip_visibility(session_dir, sequence, views, occlusion_tol_m, cap_radius_m)
    K = vis["visible"].shape[0]
    if sync is not None:
        import h5py

        with h5py.File(sync.path, "r") as f:
            timeline_us = f["timeline/os_timestamp_us"][()]
        gt_us = load_groundtruth(session_dir, sequence).timeline["os_time_us"]
        pulse = match_timeline(timeline_us, gt_us, 5000)
    else:
        pulse = np.arange(K)
    todo = range(len(pulse)) if frames is None else [int(t) for t in frames]
    rows = []
    for t in todo:
        k = int(pulse[t])
        if k < 0:
            continue
        for j, tok in enumerate(vis["views"]):
            for f in range(5):
                if not vis["visible"][k, j, f] or rng.random() < miss_prob:
                    continue
                u, v = vis["uv"][k, j, f] + rng.normal(0.0, noise_px, 2)
                if rng.random() < outlier_prob:
                    a = rng.uniform(0, 2 * np.pi)
                    r = rng.uniform(*outlier_px)
                    u, v = u + r * np.cos(a), v + r * np.sin(a)
                W, H = vis["sizes"][tok]
                if not (-0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5):
                    continue  # a click can only land inside the image
                rows.append({"sequence": sequence, "frame": t, "camera": tok, "finger": FINGERS[f],
                             "u": float(u), "v": float(v), "annotator": annotator})
    return ManualClicks.from_rows(rows, source=f"<simulated {sequence}>")


__all__ = ["CLICK_COLUMNS", "ClickFileError", "FINGERS", "ManualClicks", "TIP_KEYPOINTS", "raise_click_error",
           "read_clicks", "simulate_clicks", "tip_visibility", "write_clicks"]
