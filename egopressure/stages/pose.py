"""The pose stage: pose optimization (`egopressure.fit.pose_optimization`)
of one annotated sequence in the store, with the betas of its participant's
and hand's β-calibration; writes the per-frame MANO parameters, losses and
flags (docs/store-layout.md, `pose`)."""

from __future__ import annotations

import time

import numpy as np

from egopressure.assets import hand_model_files
from egopressure.fit.config import PoseConfig
from egopressure.fit.inputs import InitEstimate
from egopressure.fit.observations import ObservationSource
from egopressure.fit.pose_optimization import FLAG_BETAS_FALLBACK, LOSS_NAMES, Fitter, SequenceFit, optimize_sequence
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.stages.contract import StageDef

STAGE = StageDef("pose", code=__name__, version="1", files=hand_model_files)


def resolve_betas(meta, calibration, init: InitEstimate, cfg: PoseConfig) -> tuple[np.ndarray, str, int]:
    """The betas for a sequence: from its participant's β-calibration (checked
    to be the same participant and hand), else init's median if
    `betas_fallback` is "init" (flag FLAG_BETAS_FALLBACK), else an error.
    Returns (betas (10,), source description, extra frame flags)."""
    from egopressure.fit.calibration import CalibrationError, CalibrationMissingError, missing_calibration_message
    from egopressure.fit.inputs import Calibration

    if calibration is not None:
        cal = Calibration.load(calibration)
        if (cal.participant, cal.hand_side) != (meta.participant_id, meta.hand_side):
            raise CalibrationError(f"sequence {meta.name!r} ({meta.participant_id}, {meta.hand_side} hand) got the "
                                   f"calibration of {cal.participant}, {cal.hand_side} hand ({calibration.path})")
        return cal.betas, f"calibration:{calibration.sequence}", FLAG_BETAS_FALLBACK if cal.fallback else 0
    if cfg.betas_fallback == "init":
        return init.median_betas(), "init-fallback", FLAG_BETAS_FALLBACK
    raise CalibrationMissingError(missing_calibration_message(meta))


def run_pose(store, ingest, sync, init, calibration, cfg: PoseConfig, progress: Progress = NULL_PROGRESS, *,
             device=None):
    """The pose stage (layout: docs/store-layout.md `pose`): pose optimization
    of every annotatable frame of the sequence in `store`.

    ingest, sync, init: StageRefs of this sequence; calibration: the StageRef
    of its participant's and hand's β-calibration (in the calibration
    sequence's store), or None (an error unless `cfg.betas_fallback` is
    "init"). `device`: torch device (None: CUDA if available); not part of
    the stage key."""
    upstream = {"ingest": ingest, "sync": sync, "init": init}
    if calibration is not None:
        upstream["calibration"] = calibration

    def compute(out) -> None:
        _pose_stage(out, store, ingest, sync, init, calibration, cfg, progress, device)

    return STAGE.run(store, upstream, cfg, compute)


def _pose_stage(out, store, ingest, sync, init, calibration, cfg: PoseConfig, progress: Progress, device) -> None:
    from egopressure.io.frames import SequenceFrames

    t0 = time.perf_counter()
    with SequenceFrames(ingest, sync) as frames:
        meta = frames.meta
        est = InitEstimate.load(init)
        betas, source_name, extra = resolve_betas(meta, calibration, est, cfg)
        fitter = Fitter(cfg.assets, meta.hand_side, cfg.render, device)
        src = ObservationSource(frames, est, cfg.render, fitter.device, cfg.assets.obstacle_boxes)
        res = optimize_sequence(fitter, src, est, betas, cfg, progress=progress, prefix="pose")
        est.close()
    write_pose_result(out, res, fitter, betas, cfg.n_pca, extra)
    f = out.h5
    f.attrs["hand_side"] = meta.hand_side
    f.attrs["hand_model"] = cfg.assets.hand_model
    f.attrs["participant"] = meta.participant_id
    f.attrs["betas_source"] = source_name
    seconds = time.perf_counter() - t0
    ann = res.has_annotation
    n = max(int(ann.sum()), 1)
    out.metrics.update({
        "frames_annotated": float(ann.sum()), "frames_flagged": float((res.flags != 0).sum()),
        "seconds": seconds, "seconds_per_frame": seconds / n,
        "render_share": fitter.timer.seconds.get("render", 0.0) / max(seconds, 1e-9),
    })
    for i, k in enumerate(LOSS_NAMES):
        if ann.any():
            out.metrics[k] = float(np.nanmean(res.losses[ann, i]))
    out.summary["betas_source"] = source_name
    # wall-clock figures are metrics (never part of what a stage's content is compared on)
    out.metrics.update({f"seconds_{k}": float(v) for k, v in fitter.timer.seconds.items()})
    for k, v in out.metrics.items():
        progress.metric(f"pose/{k}", v)


def write_pose_result(out, res: SequenceFit, fitter: Fitter, betas: np.ndarray, n_pca: int, extra_flags: int = 0) -> None:
    """Write a `SequenceFit` as the pose layout (docs/store-layout.md `pose`)."""
    T = len(res.has_annotation)
    ann = res.has_annotation
    full_pose = np.full((T, 48), np.nan)
    full_pose[ann] = np.concatenate([res.orient[ann], res.pca[ann] @ fitter.components[:n_pca]], 1)
    f = out.h5
    from egopressure.io.store import write_array

    f["full_pose"] = full_pose.astype(np.float32)
    f["pose_pca"] = res.pca.astype(np.float32)
    f["transl"] = res.transl
    f["betas"] = np.repeat(np.asarray(betas, np.float32)[None], T, 0)
    write_array(f, "vertices", res.vertices.astype(np.float32), chunk_frames=8)
    write_array(f, "joints", res.keypoints.astype(np.float32), chunk_frames=8)
    write_array(f, "normals", res.normals.astype(np.float32), chunk_frames=8)
    f["losses"] = res.losses.astype(np.float32)
    f["losses"].attrs["loss_names"] = list(LOSS_NAMES)
    f["has_annotation"] = ann
    flags = res.flags.copy()
    flags[ann] |= np.uint8(extra_flags)
    f["flags"] = flags
    f["flags"].attrs["bits"] = ("1: fewer usable views than min_views; 2: betas from init (no calibration); 4: no init; "
                                "8: the optimization left the frame worse than its start, which is kept")


__all__ = ["STAGE", "resolve_betas", "run_pose", "write_pose_result"]
