"""β-calibration (paper, "Annotation refinement", β-calibration) and the
calibration stage.

Each participant records, per hand, a calibration sequence: the hand turns
slowly, fingers spread, so every camera sees it. On it the MANO betas are
optimized jointly with the per-frame pose and translation, with the
pose-optimization objective plus an l2 penalty on the betas; the betas are
one variable shared by every batch (carried from batch to batch), and the
usable frames t with t % `frame_stride` == 0 are fitted (init initializes
only those on a calibration sequence: `InitConfig.calibration_frame_stride`).
The other sequences of that participant and hand take these betas as fixed
(`run_pose(..., calibration=ref)`).

Two details keep it from diverging. The fitted frames are a strided subset
of a hand that turns, so L_temp counts only triplets of frames that are
consecutive on the timeline (`PoseConfig.temporal_max_gap_frames`; with a
stride of 2 there are none): treating the subset as consecutive made the
skipped motion look like large accelerations, and the term fought the
images. And each beta's Adam step is scaled by how far it moves the mesh
(`betas_step_scale`), so betas the silhouettes hardly see stay near their
start instead of drifting under Adam's per-coordinate normalisation.

`calibration_plan` maps each sequence of a session to its calibration
sequence, so the flow can run calibrations first and make the other
sequences depend on them; a hand without one is a `CalibrationMissingError`
unless the pose config falls back to init's betas (flagged).
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import numpy as np

from egopressure.assets import hand_model_files
from egopressure.fit.config import CalibrationConfig
from egopressure.fit.inputs import InitEstimate
from egopressure.fit.observations import ObservationSource
from egopressure.fit.pose_optimization import Fitter, annotatable_frames, optimize_sequence
from egopressure.io.frames import SequenceFrames
from egopressure.io.raw import SequenceMeta
from egopressure.io.store import SequenceStore, StageWriter
from egopressure.pipeline import StageDef, StageRef, StageResult
from egopressure.progress import NULL_PROGRESS, Progress

STAGE = StageDef("calibration", code=__name__, version="1", files=hand_model_files)


class CalibrationMissingError(RuntimeError):
    """A sequence's participant and hand have no β-calibration sequence."""


class CalibrationError(ValueError):
    """β-calibration was asked of a sequence that cannot give it."""


def calibration_plan(sequences: Mapping[str, SequenceMeta]) -> dict[str, str | None]:
    """sequence name -> the name of the calibration sequence of its participant
    and hand (itself for a calibration sequence), None where there is none.
    Raises CalibrationError if a participant and hand have two."""
    calib: dict[tuple[str, str], str] = {}
    for name, meta in sequences.items():
        if meta.is_calibration:
            key = (meta.participant_id, meta.hand_side)
            if key in calib:
                raise CalibrationError(f"participant {key[0]}, {key[1]} hand: two calibration sequences "
                                       f"({calib[key]!r} and {name!r})")
            calib[key] = name
    return {name: calib.get((m.participant_id, m.hand_side)) for name, m in sequences.items()}


def missing_calibration_message(meta: SequenceMeta) -> str:
    return (f"sequence {meta.name!r}: participant {meta.participant_id}, {meta.hand_side} hand has no β-calibration "
            f"sequence (record its calibration_routine, or set pose.betas_fallback=init to use init's betas; "
            f"such frames are flagged)")


def betas_step_scale(model) -> np.ndarray:
    """(10,) per-beta step scale: mean vertex displacement per unit beta
    (norm of the shape blend shape, averaged over vertices) over the largest."""
    effect = np.linalg.norm(np.asarray(model.shapedirs, dtype=np.float64), axis=1).mean(0)
    return effect / max(float(effect.max()), 1e-12)


def run_calibration(store: SequenceStore, ingest: StageRef, sync: StageRef, init: StageRef, cfg: CalibrationConfig,
                    progress: Progress = NULL_PROGRESS, *, device=None) -> StageResult:
    """β-calibration on the calibration sequence in `store` (layout:
    docs/store-layout.md `calibration`). `device`: torch device (None: CUDA
    if available); not part of the stage key."""
    upstream = {"ingest": ingest, "sync": sync, "init": init}

    def compute(out: StageWriter) -> None:
        _calibrate(out, ingest, sync, init, cfg, progress, device)

    return STAGE.run(store, upstream, cfg, compute)


def _calibrate(out: StageWriter, ingest, sync, init, cfg: CalibrationConfig, progress: Progress, device) -> None:
    t0 = time.perf_counter()
    with SequenceFrames(ingest, sync) as frames:
        meta = frames.meta
        if not meta.is_calibration:
            raise CalibrationError(f"sequence {meta.name!r} ({ingest.path}): not a β-calibration sequence "
                                   f"(sequence.json is_calibration is false)")
        est = InitEstimate.load(init)
        pcfg = cfg.pose
        fitter = Fitter(pcfg.assets, meta.hand_side, pcfg.render, device)
        src = ObservationSource(frames, est, pcfg.render, fitter.device, pcfg.assets.obstacle_boxes)
        ok, _ = annotatable_frames(src, est, pcfg.render.min_views)
        usable = np.flatnonzero(ok)
        if len(usable) == 0:
            raise CalibrationError(f"sequence {meta.name!r} ({init.path}): no frame with {pcfg.render.min_views} "
                                   f"usable views to calibrate on")
        chosen = usable[usable % cfg.frame_stride == 0]
        if len(chosen) == 0:
            raise CalibrationError(f"sequence {meta.name!r} ({init.path}): no usable frame on the frame_stride "
                                   f"{cfg.frame_stride} grid (t % {cfg.frame_stride} == 0) to calibrate on")
        start = est.median_betas() if cfg.betas_start == "init" else np.zeros(est.betas.shape[1])
        start = np.clip(start, -cfg.max_abs_beta, cfg.max_abs_beta)
        betas = fitter.tensor(start).clone()
        scale = fitter.tensor(betas_step_scale(fitter.model)) if cfg.betas_step_by_effect else None
        res = optimize_sequence(fitter, src, est, start, pcfg, frames=chosen, betas_param=betas,
                                betas_lr=cfg.lr_betas, betas_weight=cfg.weight_betas, max_abs_beta=cfg.max_abs_beta,
                                betas_step_scale=scale, progress=progress, prefix="calibration")
        est.close()
    T = len(res.has_annotation)
    full_pose = np.full((T, 48), np.nan)
    fitted = res.has_annotation
    art = res.pca[fitted] @ fitter.components[: pcfg.n_pca]
    full_pose[fitted] = np.concatenate([res.orient[fitted], art], 1)
    f = out.h5
    f["betas"] = res.betas.astype(np.float32)
    f["full_pose"] = full_pose.astype(np.float32)
    f["transl"] = res.transl
    f["frames"] = np.flatnonzero(fitted).astype(np.int64)
    f["losses"] = res.losses.astype(np.float32)
    from egopressure.fit.pose_optimization import LOSS_NAMES

    f["losses"].attrs["loss_names"] = list(LOSS_NAMES)
    f.attrs["participant"] = meta.participant_id
    f.attrs["hand_side"] = meta.hand_side
    f.attrs["hand_model"] = pcfg.assets.hand_model
    f.attrs["fallback"] = False
    f.attrs["betas_start"] = start.astype(np.float32)
    seconds = time.perf_counter() - t0
    out.metrics.update({
        "frames_fitted": float(fitted.sum()),
        "betas_norm": float(np.linalg.norm(res.betas)),
        "betas_change": float(np.linalg.norm(res.betas - start)),
        "L_M": float(np.nanmean(res.losses[fitted, 2])),
        "L_D": float(np.nanmean(res.losses[fitted, 4])),
        "seconds": seconds,
    })
    out.summary["betas"] = [float(b) for b in res.betas]
    out.summary["participant"] = meta.participant_id
    out.summary["hand_side"] = meta.hand_side
    for k, v in out.metrics.items():
        progress.metric(f"calibration/{k}", v)


__all__ = ["CalibrationError", "CalibrationMissingError", "STAGE", "betas_step_scale", "calibration_plan",
           "missing_calibration_message", "run_calibration"]
