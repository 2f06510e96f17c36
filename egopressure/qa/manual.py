"""Evaluation against manual nail-tip annotations (paper, supplementary
"Manual Annotation and Inspection").

Annotators click the visible nail tips in the colour images of a sequence's
cameras (file format: docs/manual-annotations.md). Each tip (frame, finger)
clicked in at least 2 views is triangulated (DLT on undistorted pixels,
`egopressure.init.triangulation`) over the largest subset of its views whose
reprojection errors are all within `max_reprojection_px` (2 px, as the
paper); a tip without 2 such views is dropped. The kept 3D tips are
the reference for the 3D tips error (mm) of the annotation (the shape stage's
`joint_position` tips, or the pose stage's) and of init.

- `read_clicks(path)` -> `ManualClicks` (CSV or JSON; errors name file, line, field);
- `write_clicks(clicks, path)` (CSV);
- `triangulate_clicks(clicks, frames)` -> `TriangulatedTips` (one sequence);
- `evaluate_against_clicks(store or refs, clicks)` -> dict; `pool_evaluations`;
- `simulate_clicks(session_dir, sequence, noise_px, seed)`: clicks of a
  simulated session from its ground truth, with visibility (in the image, in
  the hand mask, no mesh triangle between the camera and the tip) and click
  noise (Gaussian jitter, missed tips, a few gross mistakes).

Units: pixels of the stored colour image (distorted, OpenCV convention:
centre of pixel (0, 0) at (0, 0)); world metres; errors in millimetres.
"""

from __future__ import annotations

import csv
import io
import json
import os
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN, STATIC_TOKENS, project_points, undistort_pixels

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")
"""Finger names of the click file, in the order of the tips."""
TIP_KEYPOINTS: tuple[int, ...] = (4, 8, 12, 16, 20)
"""Release keypoint index of each finger's tip (FORMATS.md)."""
CLICK_COLUMNS: tuple[str, ...] = ("sequence", "frame", "camera", "finger", "u", "v")
"""Required columns of a click file."""
OPTIONAL_COLUMNS: tuple[str, ...] = ("annotator",)
MAX_REPROJECTION_PX = 2.0
"""The paper's threshold on the re-projection error of a triangulated manual tip, pixels."""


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

    def for_sequence(self, name: str) -> "ManualClicks":
        return self.select(self.sequence == name)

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


def _fail(source: str, line: int, msg: str) -> None:
    raise ClickFileError(f"{source}:{line}: {msg}")


def _validate(rows: Sequence[Mapping], source: str, lines: list[int]) -> ManualClicks:
    seq, frame, cam, fing, uv, ann = [], [], [], [], [], []
    seen: dict[tuple, int] = {}
    for row, ln in zip(rows, lines):
        missing = [c for c in CLICK_COLUMNS if row.get(c) is None or str(row.get(c)).strip() == ""]
        if missing:
            _fail(source, ln, f"field {missing[0]!r} is empty or missing")
        s = str(row["sequence"]).strip()
        try:
            fv = float(str(row["frame"]).strip())
            if not fv.is_integer():
                raise ValueError
            f = int(fv)
        except ValueError:
            _fail(source, ln, f"field 'frame': expected an integer timeline index, got {row['frame']!r}")
        if f < 0:
            _fail(source, ln, f"field 'frame': must be >= 0, got {f}")
        c = str(row["camera"]).strip()
        if c.startswith("cam-"):
            c = c[4:]
        if c not in CAMERA_TOKENS:
            hint = " (the head-mounted camera's token is 'd', not '0')" if c == "0" else ""
            _fail(source, ln, f"field 'camera': expected one of {', '.join(CAMERA_TOKENS)}, got {row['camera']!r}{hint}")
        name = str(row["finger"]).strip().lower()
        if name not in FINGERS:
            _fail(source, ln, f"field 'finger': expected one of {', '.join(FINGERS)}, got {row['finger']!r}")
        p = []
        for k in ("u", "v"):
            try:
                x = float(str(row[k]).strip())
            except ValueError:
                _fail(source, ln, f"field {k!r}: expected a number of pixels, got {row[k]!r}")
            if not np.isfinite(x) or x < -0.5:
                _fail(source, ln, f"field {k!r}: must be a finite pixel coordinate >= -0.5, got {row[k]!r}")
            p.append(x)
        a = str(row.get("annotator") or "").strip()
        key = (s, f, c, name, a)
        if key in seen:
            _fail(source, ln, f"duplicate click of {name} in camera {c} at frame {f} by annotator {a!r} "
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
                _fail(src, i, f"unknown field {extra[0]!r} (fields: {', '.join(CLICK_COLUMNS + OPTIONAL_COLUMNS)})")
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
            _fail(src, hline, f"header: column {c!r} is missing (columns: {','.join(CLICK_COLUMNS)}[,annotator])")
    for h in header:
        if h not in CLICK_COLUMNS + OPTIONAL_COLUMNS:
            _fail(src, hline, f"header: unknown column {h!r}")
    rows, rlines = [], []
    for (ln, _), rec in zip(lines[1:], records[1:]):
        if len(rec) != len(header):
            _fail(src, ln, f"expected {len(header)} fields ({','.join(header)}), got {len(rec)}")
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


def _as_clicks(clicks) -> ManualClicks:
    return clicks if isinstance(clicks, ManualClicks) else read_clicks(clicks)


# ---------------------------------------------------------------------------------------------- triangulation


@dataclass(frozen=True)
class TriangulatedTips:
    """The N tips (frame, finger) of one sequence clicked in at least one view.

    frame (N,) int64; finger (N,) int64 (FINGERS index); point (N, 3) world
    metres (NaN where dropped); n_clicked (N,) views with a click (several
    annotators of one view are averaged first); n_used (N,) views kept;
    max_residual_px (N,) largest reprojection error of the kept views
    (undistorted pixels; NaN where not triangulated); kept (N,) bool;
    reason (N,) str: "" kept, "single view", "reprojection"."""

    frame: np.ndarray
    finger: np.ndarray
    point: np.ndarray
    n_clicked: np.ndarray
    n_used: np.ndarray
    max_residual_px: np.ndarray
    kept: np.ndarray
    reason: np.ndarray
    views_skipped: int = 0
    """Clicks on a camera without a pose at that frame (the head-mounted camera without tracking)."""

    def __len__(self) -> int:
        return len(self.frame)


@dataclass
class _Views:
    """Per-camera projection for one sequence: P (3, 4) per (frame, token), intrinsics per token."""

    frames: object
    ego: bool
    _cache: dict = field(default_factory=dict)

    def camera(self, t: int, token: str):
        """(intr, R, T) or None if the camera has no pose / image at frame t."""
        fr = self.frames
        if not fr.has(t, token):
            return None
        intr = fr.calibration[token].color
        if token == EGO_TOKEN:
            if not self.ego:
                return None
            R, T = fr.pose(t, token)
            if not (np.all(np.isfinite(R)) and np.all(np.isfinite(T))):
                return None
        else:
            R, T = fr.calibration[token].R, fr.calibration[token].T
        return intr, np.asarray(R, np.float64), np.asarray(T, np.float64)


def consistent_subset(P: np.ndarray, uv: np.ndarray, max_residual_px: float = MAX_REPROJECTION_PX,
                      min_views: int = 2) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The largest subset of V views whose DLT point reprojects within
    `max_residual_px` in each of them (ties: the smallest largest residual).

    P (V, 3, 4) projection matrices, uv (V, 2) undistorted pixels. Returns
    (X (3,) world metres, used (V,) bool, residual_px (V,) of every view to X),
    or (NaN (3,), None, residuals of the all-view DLT) if no subset of
    `min_views` views is consistent. Exhaustive (V <= 8 cameras: at most 247
    subsets): rejecting the worst view first can drop a good view, because
    one bad click drags the DLT point towards itself and the residual of
    another view grows larger than its own."""
    from itertools import combinations

    from egopressure.init.triangulation import project, triangulate_dlt

    V = len(P)

    def fit(idx):
        w = np.zeros(V)
        w[list(idx)] = 1.0
        X = triangulate_dlt(P, uv, w)
        if not np.all(np.isfinite(X)):
            return X, np.full(V, np.inf)
        depth = np.concatenate([X, [1.0]]) @ P[:, 2, :].T
        r = np.linalg.norm(project(P, X) - uv, axis=-1)
        return X, np.where(depth > 0, r, np.inf)

    for size in range(V, min_views - 1, -1):
        best = None
        for idx in combinations(range(V), size):
            X, r = fit(idx)
            worst = r[list(idx)].max()
            if worst <= max_residual_px and (best is None or worst < best[0]):
                best = (worst, X, idx, r)
        if best is not None:
            used = np.zeros(V, bool)
            used[list(best[2])] = True
            return best[1], used, best[3]
    X, r = fit(range(V))
    return np.full(3, np.nan), None, r


def triangulate_clicks(clicks: ManualClicks, frames, *, max_reprojection_px: float = MAX_REPROJECTION_PX,
                       min_views: int = 2, use_ego: bool | None = None) -> TriangulatedTips:
    """Triangulate the clicked tips of one sequence.

    `clicks`: the sequence's clicks (ManualClicks.for_sequence); `frames`: its
    `egopressure.io.frames.SequenceFrames` (calibration, which camera has an
    image at each timeline frame, and with tracking the head-mounted
    camera's poses). Clicks are undistorted with the colour intrinsics and
    the tip is the DLT over the largest subset of its views (at least
    `min_views`) whose reprojection errors are all within
    `max_reprojection_px` (`consistent_subset`). `use_ego`: include clicks on the
    head-mounted camera (default: when `frames` has tracking).
    Raises ClickFileError for a click at a frame outside the timeline, on a
    camera that has no image at that frame, or outside the image."""
    from egopressure.init.triangulation import projection_matrix

    if len(set(clicks.sequence.tolist())) > 1:
        raise ValueError(f"triangulate_clicks: clicks of one sequence expected, got {clicks.sequences}")
    if use_ego is None:
        use_ego = frames.refs.get("tracking") is not None
    views = _Views(frames, bool(use_ego))
    T = len(frames)
    groups: dict[tuple[int, int], dict[str, list[int]]] = {}
    skipped = 0
    for i in range(len(clicks)):
        t, tok = int(clicks.frame[i]), str(clicks.camera[i])
        if t >= T:
            _fail(clicks.source, int(clicks.line[i]), f"field 'frame': {t} is outside the sequence's timeline (0..{T - 1})")
        if not frames.has(t, tok):
            _fail(clicks.source, int(clicks.line[i]), f"field 'camera': camera {tok} has no image at frame {t}")
        intr = frames.calibration[tok].color
        u, v = clicks.uv[i]
        if u > intr.width - 0.5 or v > intr.height - 0.5:
            _fail(clicks.source, int(clicks.line[i]),
                  f"field {'u' if u > intr.width - 0.5 else 'v'!r}: ({u:g}, {v:g}) is outside camera {tok}'s "
                  f"{intr.width} x {intr.height} image")
        if views.camera(t, tok) is None:
            skipped += 1
            continue
        groups.setdefault((t, int(clicks.finger[i])), {}).setdefault(tok, []).append(i)
    keys = sorted(groups)
    N = len(keys)
    point = np.full((N, 3), np.nan)
    n_clicked = np.zeros(N, np.int64)
    n_used = np.zeros(N, np.int64)
    max_res = np.full(N, np.nan)
    reason = np.full(N, "", dtype=object)
    for n, (t, fi) in enumerate(keys):
        per_view = groups[(t, fi)]
        n_clicked[n] = len(per_view)
        if len(per_view) < min_views:
            reason[n] = "single view"
            continue
        P, uv = [], []
        for tok, idx in sorted(per_view.items()):
            intr, R, Tv = views.camera(t, tok)
            # several annotators of one view: their mean click
            uv.append(undistort_pixels(clicks.uv[idx].mean(0, keepdims=True), intr)[0])
            P.append(projection_matrix(intr.K, R, Tv))
        X, used, res = consistent_subset(np.asarray(P), np.asarray(uv), max_reprojection_px, min_views)
        if used is not None:
            point[n] = X
            n_used[n] = int(used.sum())
            max_res[n] = float(res[used].max())
        else:
            reason[n] = "reprojection"
    kept = reason == ""
    return TriangulatedTips(np.asarray([k[0] for k in keys], np.int64), np.asarray([k[1] for k in keys], np.int64),
                            point, n_clicked, n_used, max_res, kept.astype(bool), reason, skipped)


# ------------------------------------------------------------------------------------------------ evaluation


def _ref(store, stage: str):
    from egopressure.pipeline import StageRef

    return StageRef(store.sequence, stage, store.info(stage).key, str(store.stage_path(stage)))


def _resolve_refs(source) -> dict:
    """A SequenceStore -> its stage refs; a mapping of refs passes through."""
    if isinstance(source, Mapping):
        return {k: v for k, v in source.items() if v is not None}
    refs = {}
    for stage in ("ingest", "sync", "tracking", "init", "pose", "shape"):
        if source.has(stage):
            refs[stage] = _ref(source, stage)
    return refs


def _init_keypoints(init_path: str, hand_model: str) -> np.ndarray:
    """(T, 21, 3) keypoints of init's hand: the stage's `init_keypoints`, else MANO(betas, full_pose) + transl."""
    import h5py

    with h5py.File(init_path, "r") as f:
        if "init_keypoints" in f:
            return f["init_keypoints"][()].astype(np.float64)
        betas, fp, tr = (f[k][()].astype(np.float64) for k in ("betas", "full_pose", "transl"))
        side = str(f.attrs.get("hand_side", "right"))
    import torch

    from egopressure.fit.inputs import load_hand_model
    from egopressure.hand import HandLayer

    T = len(fp)
    out = np.full((T, 21, 3), np.nan)
    ok = np.isfinite(betas).all(1) & np.isfinite(fp).all(1) & np.isfinite(tr).all(1)
    if ok.any():
        layer = HandLayer(load_hand_model(hand_model, side))
        t64 = lambda a: torch.as_tensor(a[ok], dtype=torch.float64)  # noqa: E731
        with torch.no_grad():
            out[ok] = layer(t64(betas), full_pose=t64(fp), transl=t64(tr)).keypoints.numpy()
    return out


def _annotation_keypoints(refs: dict) -> tuple[str, np.ndarray]:
    """("shape" or "pose", (T, 21, 3) keypoints, NaN on frames without annotation)."""
    import h5py

    for stage, name in (("shape", "joint_position"), ("pose", "joints")):
        if stage in refs:
            with h5py.File(refs[stage].path, "r") as f:
                kp = f[name][()].astype(np.float64)
                has = f["has_annotation"][()].astype(bool)
            kp[~has] = np.nan
            return stage, kp
    raise ValueError("evaluate_against_clicks: needs the shape or the pose stage")


def _stats(err_mm: np.ndarray, finger: np.ndarray) -> dict:
    ok = np.isfinite(err_mm)
    e = err_mm[ok]
    out = {"n": int(ok.sum()), "mean_mm": None, "median_mm": None, "std_mm": None, "per_finger_mean_mm": {}}
    if e.size:
        out.update(mean_mm=float(e.mean()), median_mm=float(np.median(e)), std_mm=float(e.std()))
        for i, name in enumerate(FINGERS):
            sel = ok & (finger == i)
            out["per_finger_mean_mm"][name] = float(err_mm[sel].mean()) if sel.any() else None
    return out


def evaluate_against_clicks(source, clicks, *, max_reprojection_px: float = MAX_REPROJECTION_PX,
                            hand_model: str | None = None, use_ego: bool | None = None) -> dict:
    """3D tips error of a sequence's annotation and of its init against the
    tips triangulated from manual clicks.

    `source`: the sequence's SequenceStore, or a mapping of StageRefs with
    "ingest", "sync", "init" and "shape" and/or "pose" (optionally
    "tracking", for clicks on the head-mounted camera); `clicks`: ManualClicks
    or a click file path (only the store's sequence is used). The annotation
    is the shape stage's `joint_position` tips (the pose stage's `joints`
    without a shape stage); frames it did not annotate are left out of its
    error (counted in `tips_not_annotated`). `hand_model`: the model of
    init's MANO parameters (default: the pose stage's, else "synthetic").

    Returns a JSON-friendly dict: sequence, annotation_stage, clicks,
    tips_clicked, tips_kept, tips_dropped_single_view,
    tips_dropped_reprojection, views_rejected (views removed from kept tips),
    tips_not_annotated, max_reprojection_px, annotation and init (each: n,
    mean_mm, median_mm, std_mm, per_finger_mean_mm) and per_tip (frame,
    finger, annotation_mm, init_mm lists, for `pool_evaluations`)."""
    from egopressure.io.frames import SequenceFrames

    refs = _resolve_refs(source)
    for need in ("ingest", "sync", "init"):
        if need not in refs:
            raise ValueError(f"evaluate_against_clicks: the {need!r} stage is missing")
    sequence = refs["ingest"].sequence
    clicks = _as_clicks(clicks).for_sequence(sequence)
    stage, kp = _annotation_keypoints(refs)
    if hand_model is None:
        hand_model = "synthetic"
        if "pose" in refs:
            import h5py

            with h5py.File(refs["pose"].path, "r") as f:
                hand_model = str(f.attrs.get("hand_model", "synthetic"))
    init_kp = _init_keypoints(refs["init"].path, hand_model)
    with SequenceFrames(refs["ingest"], refs["sync"], refs.get("tracking")) as frames:
        tips = triangulate_clicks(clicks, frames, max_reprojection_px=max_reprojection_px, use_ego=use_ego)
    k = tips.kept
    fr, fi, X = tips.frame[k], tips.finger[k], tips.point[k]
    tip_idx = np.asarray(TIP_KEYPOINTS)[fi]
    ann_mm = np.linalg.norm(kp[fr, tip_idx] - X, axis=-1) * 1000.0 if k.any() else np.zeros(0)
    init_mm = np.linalg.norm(init_kp[fr, tip_idx] - X, axis=-1) * 1000.0 if k.any() else np.zeros(0)
    return {
        "sequence": sequence,
        "annotation_stage": stage,
        "clicks": int(len(clicks)),
        "tips_clicked": int(len(tips)),
        "tips_kept": int(k.sum()),
        "tips_dropped_single_view": int((tips.reason == "single view").sum()),
        "tips_dropped_reprojection": int((tips.reason == "reprojection").sum()),
        "views_rejected": int((tips.n_clicked - tips.n_used)[k].sum()),
        "views_skipped_no_pose": int(tips.views_skipped),
        "tips_not_annotated": int((~np.isfinite(ann_mm)).sum()),
        "max_reprojection_px": float(max_reprojection_px),
        "annotation": _stats(ann_mm, fi),
        "init": _stats(init_mm, fi),
        "per_tip": {"frame": fr.tolist(), "finger": [FINGERS[i] for i in fi],
                    "annotation_mm": [None if not np.isfinite(e) else float(e) for e in ann_mm],
                    "init_mm": [None if not np.isfinite(e) else float(e) for e in init_mm]},
    }


def pool_evaluations(results: Sequence[dict]) -> dict:
    """Pool `evaluate_against_clicks` results of several sequences: summed
    counts, statistics over all their kept tips."""
    count_keys = ("clicks", "tips_clicked", "tips_kept", "tips_dropped_single_view", "tips_dropped_reprojection",
                  "views_rejected", "views_skipped_no_pose", "tips_not_annotated")
    out: dict = {k: int(sum(r[k] for r in results)) for k in count_keys}
    out["sequences"] = [r["sequence"] for r in results]
    fingers = np.asarray([FINGERS.index(f) for r in results for f in r["per_tip"]["finger"]], np.int64)
    for name, key in (("annotation", "annotation_mm"), ("init", "init_mm")):
        e = np.asarray([np.nan if x is None else x for r in results for x in r["per_tip"][key]], float)
        out[name] = _stats(e, fingers)
    return out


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
    "views": tuple of tokens, "sizes": {token: (width, height)}}."""
    from egopressure.io.raw import read_raw_session
    from egopressure.synth import load_groundtruth

    gt = load_groundtruth(session_dir, sequence)
    calib = read_raw_session(session_dir).calibration
    K = gt.n_frames
    tips = np.ascontiguousarray(gt.mesh["keypoints"][:, list(TIP_KEYPOINTS)], dtype=np.float64)
    verts = gt.mesh["vertices"].astype(np.float64)
    faces = gt.mesh["faces"]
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


__all__ = ["CLICK_COLUMNS", "ClickFileError", "FINGERS", "MAX_REPROJECTION_PX", "ManualClicks", "TIP_KEYPOINTS",
           "TriangulatedTips", "consistent_subset", "evaluate_against_clicks", "pool_evaluations", "read_clicks", "simulate_clicks",
           "tip_visibility", "triangulate_clicks", "write_clicks"]
