"""The β-calibration stage: on a participant's calibration sequence, the MANO
betas with per-frame pose (`egopressure.fit.calibration`, the paper's
β-calibration); writes betas, poses and losses (docs/store-layout.md,
`calibration`). The other sequences of that participant and hand take its
betas (`egopressure.stages.pose`)."""

from __future__ import annotations

import time

import numpy as np

from egopressure.assets import hand_model_files
from egopressure.fit.calibration import CalibrationError, calibrate_betas
from egopressure.fit.config import CalibrationConfig
from egopressure.fit.inputs import InitEstimate
from egopressure.fit.observations import ObservationSource
from egopressure.fit.pose_optimization import Fitter
from egopressure.io.frames import SequenceFrames
from egopressure.io.store import SequenceStore, StageWriter
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.stages.contract import StageDef, StageRef, StageResult

STAGE = StageDef("calibration", code=__name__, version="1", files=hand_model_files)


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
        res, start = calibrate_betas(fitter, src, est, cfg, f"sequence {meta.name!r} ({init.path})", progress)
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


__all__ = ["STAGE", "run_calibration"]
