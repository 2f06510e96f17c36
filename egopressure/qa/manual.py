"""Evaluation against manual nail-tip annotations (paper, supplementary
"Manual Annotation and Inspection").

Annotators click the visible nail tips in the colour images of a sequence's
cameras (`egopressure.qa.clicks`, file format: docs/manual-annotations.md).
Each tip (frame, finger) clicked in at least 2 views is triangulated
(`egopressure.qa.tip_triangulation`) over the largest subset of its views
whose reprojection errors are all within `max_reprojection_px` (2 px, as the
paper); a tip without 2 such views is dropped. The kept 3D tips are the
reference for the 3D tips error (mm) of the annotation (the shape stage's
`joint_position` tips, or the pose stage's) and of init.

- `evaluate_against_clicks(store or refs, clicks)` -> dict; `pool_evaluations`.

Units: world metres; errors in millimetres.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from egopressure.qa.clicks import FINGERS, TIP_KEYPOINTS, ManualClicks
from egopressure.qa.clicks import read_clicks
from egopressure.qa.tip_triangulation import MAX_REPROJECTION_PX, triangulate_clicks
from egopressure.stages.contract import StageRef


def _resolve_refs(source) -> dict:
    """A SequenceStore -> its stage refs; a mapping of refs passes through."""
    if isinstance(source, Mapping):
        return {k: v for k, v in source.items() if v is not None}
    refs = {}
    for stage in ("ingest", "sync", "tracking", "init", "pose", "shape"):
        if source.has(stage):
            refs[stage] = StageRef.of(source, stage)
    return refs


def _as_clicks(clicks) -> ManualClicks:
    return clicks if isinstance(clicks, ManualClicks) else read_clicks(clicks)


def read_init_keypoints(init_path: str, hand_model: str) -> np.ndarray:
    """(T, 21, 3) keypoints of init's hand: the stage's `init_keypoints`, else MANO(betas, full_pose) + transl."""
    import h5py

    with h5py.File(init_path, "r") as f:
        if "init_keypoints" in f:
            return f["init_keypoints"][()].astype(np.float64)
        betas, fp, tr = (f[k][()].astype(np.float64) for k in ("betas", "full_pose", "transl"))
        side = str(f.attrs.get("hand_side", "right"))
    import torch

    from egopressure.hand import HandLayer
    from egopressure.hand.loader import load_hand_model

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
    sequence = refs["ingest"].id
    clicks = _as_clicks(clicks).for_sequence(refs["ingest"].sequence, refs["ingest"].session)
    stage, kp = _annotation_keypoints(refs)
    if hand_model is None:
        hand_model = "synthetic"
        if "pose" in refs:
            import h5py

            with h5py.File(refs["pose"].path, "r") as f:
                hand_model = str(f.attrs.get("hand_model", "synthetic"))
    init_kp = read_init_keypoints(refs["init"].path, hand_model)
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


__all__ = ["evaluate_against_clicks", "pool_evaluations", "read_init_keypoints"]
