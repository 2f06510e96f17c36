"""β-calibration (paper, "Annotation refinement", β-calibration):
`calibrate_betas`; the stage is `egopressure.stages.calibration`.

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

from collections.abc import Mapping

import numpy as np

from egopressure.fit.config import CalibrationConfig
from egopressure.fit.inputs import InitEstimate
from egopressure.fit.observations import ObservationSource
from egopressure.fit.pose_optimization import Fitter, SequenceFit, annotatable_frames, optimize_sequence
from egopressure.io.raw import SequenceMeta
from egopressure.progress import NULL_PROGRESS, Progress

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


def calibrate_betas(fitter: Fitter, source: ObservationSource, init: InitEstimate, cfg: CalibrationConfig,
                    where: str = "the sequence", progress: Progress = NULL_PROGRESS) -> tuple[SequenceFit, np.ndarray]:
    """β-calibration (module docstring): the MANO betas, one variable shared by
    every batch, optimized with the per-frame pose and translation on the
    usable frames t with t % `cfg.frame_stride` == 0, under the pose objective
    of `cfg.pose` plus the l2 penalty on the betas. Returns the fit (its
    `betas` (10,)) and the start betas (10,). `where` names the sequence in
    errors (CalibrationError: no usable frame on the grid)."""
    pcfg = cfg.pose
    ok, _ = annotatable_frames(source, init, pcfg.render.min_views)
    usable = np.flatnonzero(ok)
    if len(usable) == 0:
        raise CalibrationError(f"{where}: no frame with {pcfg.render.min_views} usable views to calibrate on")
    chosen = usable[usable % cfg.frame_stride == 0]
    if len(chosen) == 0:
        raise CalibrationError(f"{where}: no usable frame on the frame_stride {cfg.frame_stride} grid "
                               f"(t % {cfg.frame_stride} == 0) to calibrate on")
    start = init.median_betas() if cfg.betas_start == "init" else np.zeros(init.betas.shape[1])
    start = np.clip(start, -cfg.max_abs_beta, cfg.max_abs_beta)
    betas = fitter.tensor(start).clone()
    scale = fitter.tensor(betas_step_scale(fitter.model)) if cfg.betas_step_by_effect else None
    res = optimize_sequence(fitter, source, init, start, pcfg, frames=chosen, betas_param=betas,
                            betas_lr=cfg.lr_betas, betas_weight=cfg.weight_betas, max_abs_beta=cfg.max_abs_beta,
                            betas_step_scale=scale, progress=progress, prefix="calibration")
    return res, start


def betas_step_scale(model) -> np.ndarray:
    """(10,) per-beta step scale: mean vertex displacement per unit beta
    (norm of the shape blend shape, averaged over vertices) over the largest."""
    effect = np.linalg.norm(np.asarray(model.shapedirs, dtype=np.float64), axis=1).mean(0)
    return effect / max(float(effect.max()), 1e-12)



__all__ = ["CalibrationError", "CalibrationMissingError", "betas_step_scale", "calibrate_betas", "calibration_plan",
           "missing_calibration_message"]
