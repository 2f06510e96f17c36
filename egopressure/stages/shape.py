"""The shape stage: shape refinement and pressure reprojection
(`egopressure.fit.shape_refinement`) of every frame the pose stage annotated;
writes the release-format annotation with losses, visibility and the
pressure UV map (docs/store-layout.md, `shape`)."""

from __future__ import annotations

import time

import numpy as np

from egopressure.assets import hand_model_files
from egopressure.fit.config import ShapeConfig
from egopressure.fit.inputs import InitEstimate, PoseResult
from egopressure.fit.observations import ObservationSource
from egopressure.fit.pose_optimization import Fitter
from egopressure.fit.pressure_render import pressure_reprojection_metrics
from egopressure.fit.shape_refinement import LOSS_NAMES, ShapeRefiner, refine_sequence, uv_pressure_to_release
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.stages.contract import StageDef

STAGE = StageDef("shape", code=__name__, version="1", files=hand_model_files)


def run_shape(store, ingest, sync, init, pose, cfg: ShapeConfig, progress: Progress = NULL_PROGRESS, *, device=None):
    """The shape stage (layout: docs/store-layout.md `shape`): shape
    refinement and pressure reprojection of every frame the pose stage
    annotated. ingest, sync, init, pose: StageRefs of this sequence;
    `device`: torch device (None: CUDA if available), not part of the key."""
    upstream = {"ingest": ingest, "sync": sync, "init": init, "pose": pose}

    def compute(out) -> None:
        _shape_stage(out, ingest, sync, init, pose, cfg, progress, device)

    return STAGE.run(store, upstream, cfg, compute)


def _shape_stage(out, ingest, sync, init, pose_ref, cfg: ShapeConfig, progress: Progress, device) -> None:
    from egopressure.io.frames import SequenceFrames
    from egopressure.io.release_schema import ShapeAnnotation, write_shape_annotation

    t0 = time.perf_counter()
    pose = PoseResult.load(pose_ref)
    with SequenceFrames(ingest, sync) as frames:
        meta = frames.meta
        kpa = np.asarray(frames.pressure_kpa(), np.float32)
        est = InitEstimate.load(init)
        if pose.hand_model != cfg.assets.hand_model:
            raise ValueError(f"shape of {pose_ref.path}: the pose was fitted with hand model {pose.hand_model!r}, "
                             f"assets.hand_model is {cfg.assets.hand_model!r}: run pose with the same assets")
        fitter = Fitter(cfg.assets, pose.hand_side, cfg.render, device)
        refiner = ShapeRefiner(fitter, cfg)
        src = ObservationSource(frames, est, cfg.render, fitter.device, cfg.assets.obstacle_boxes)
        res = refine_sequence(refiner, src, pose, kpa, progress=progress)
        est.close()
    ann = res.has_annotation
    T = len(ann)
    # keypoints: the pose stage's (of the LBS mesh; the displacement is soft tissue, not skeleton)
    joints = np.where(ann[:, None, None], pose.joints, np.nan).astype(np.float64)
    pmap, prange = uv_pressure_to_release(res.pressure_uv_kpa)
    pmap[~ann], prange[~ann] = np.nan, np.nan
    sel = lambda a, shape: np.where(ann.reshape((T,) + (1,) * len(shape)), a, np.nan)  # noqa: E731
    annotation = ShapeAnnotation(
        has_annotation=ann, hand_side=pose.hand_side, vertices=res.vertices, joint_position=joints,
        betas=sel(pose.betas, (10,)), full_pose=sel(pose.full_pose, (48,)), transl=sel(pose.transl, (3,)),
        normals=sel(pose.normals, (778, 3)), displacement=res.displacement, visible_vertices=res.visible,
        pressure_map=pmap, pressure_map_range=prange, attrs={})
    write_shape_annotation(out.h5, annotation, res.losses.astype(np.float32), list(LOSS_NAMES))
    f = out.h5
    f.attrs["hand_model"] = pose.hand_model
    f.attrs["participant"] = meta.participant_id
    from egopressure.io.store import write_array

    write_array(f, "rendered_pressure_kpa", np.nan_to_num(res.rendered_kpa).astype(np.float32), chunk_frames=8)
    f["rendered_pressure_kpa"].attrs["about"] = "the virtual render of the pressure map on the refined mesh, kPa"
    seconds = time.perf_counter() - t0
    n = max(int(ann.sum()), 1)
    out.metrics.update({"frames_annotated": float(ann.sum()), "seconds": seconds, "seconds_per_frame": seconds / n,
                        "render_share": (fitter.timer.seconds.get("render", 0.0)
                                         + fitter.timer.seconds.get("pressure_render", 0.0)) / max(seconds, 1e-9)})
    if ann.any():
        for i, k in enumerate(LOSS_NAMES):
            out.metrics[k] = float(np.nanmean(res.losses[ann, i]))
        d = np.abs(res.displacement[ann])
        out.metrics["displacement_mean_mm"] = float(d.mean() * 1000)
        out.metrics["displacement_max_mm"] = float(d.max() * 1000)
        m = pressure_reprojection_metrics(res.rendered_kpa[ann], kpa[ann], cfg.contact_threshold_kpa)
        for k, v in m.items():
            if np.isfinite(v).any():
                out.metrics[f"pressure_{k}"] = float(np.nanmean(v))
    # wall-clock figures are metrics (never part of what a stage's content is compared on)
    out.metrics.update({f"seconds_{k}": float(v) for k, v in fitter.timer.seconds.items()})
    for k, v in out.metrics.items():
        progress.metric(f"shape/{k}", v)


__all__ = ["STAGE", "run_shape"]
