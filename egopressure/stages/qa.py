"""The QA stage (docs/store-layout.md `qa`): annotation-quality metrics per
frame, flags and the "Losses by Stages" table.

Per timeline frame (columns of `frame_metrics`, names in `metric_names`):

- L_M_<stage>, L_D_<stage> for stage in init, pose, shape: hard L_M / L_D
  (`egopressure.qa.metrics.hard_render_losses`), mean over the usable views;
  the init mesh is MANO(init betas, full_pose) + transl;
- contact: 1 where the measured grid has a cell above `contact_threshold_kpa`;
- pressure_mae_kpa, pressure_contact_iou, pressure_volumetric_iou,
  pressure_correlation: the shape stage's pressure map (map x range -> kPa)
  rendered through the virtual pad camera on the shape mesh vs the measured
  grid (`pressure_reprojection_metrics`);
- with ground truth (`groundtruth` upstream: the simulator's
  `<session>.groundtruth/<sequence>.h5`), against what was rendered
  (`SequenceGroundTruth.true_surface`): mpjpe_mm_<stage> (21 keypoints) and
  tips_mm_<stage> (the 5 fingertip keypoints, the paper's "3D tips error"),
  keypoint to keypoint, and v2v_mm_<stage> (the 778 fitted vertices vs the
  deformed true surface). For a session with `hand_surface` "fitter" the
  truth is the fitter's own model: its keypoints, and V2V vertex i against
  vertex i. For "fine" (`egopressure.synth.fine_hand`) the keypoints are the
  fine hand's own joints with its nail-tip points as the tips, and V2V is
  the mean distance of each fitted vertex to the nearest point of the fine
  surface (exact point-to-triangle, `qa.metrics.vertex_to_surface_mm`): the
  two meshes share no vertices, and even a perfect fit stays at the
  representation floor (`egopressure.synth.representation_floor`).
  `V2V_DEFINITIONS` names the definition; the table's
  "groundtruth_definitions" says which one applies.

Frames are flagged (`qa_flags`), never dropped. Attribute `table_json`: the
table (`losses_by_stages`) plus the pressure and ground-truth summaries
("groundtruth": means per metric and stage, "groundtruth_definitions":
{"hand_surface", "v2v_mm": its definition}).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import h5py
import numpy as np
import torch

from egopressure.assets import hand_model_files
from egopressure.fit.inputs import InitEstimate, PoseResult
from egopressure.fit.objective import RenderObjective
from egopressure.fit.observations import ObservationSource
from egopressure.fit.pose_optimization import resolve_device
from egopressure.fit.pressure_render import VirtualPressureRenderer, pressure_reprojection_metrics
from egopressure.hand.lbs import HandLayer
from egopressure.hand.loader import load_hand_model
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.qa.clicks import TIP_KEYPOINTS
from egopressure.qa.config import QaConfig
from egopressure.qa.metrics import (FLAG_BITS, GROUNDTRUTH_METRICS, STAGES, V2V_DEFINITIONS, hard_render_losses,
                                    losses_by_stages, match_timeline, mpjpe_mm, qa_flags, v2v_mm, vertex_to_surface_mm,
                                    view_mean)
from egopressure.stages.contract import RawRef, StageDef

STAGE = StageDef("qa", code=__name__, version="1", files=hand_model_files)


def groundtruth_for(raw: RawRef | None = None, session_dir: str | Path | None = None,
                    sequence: str | None = None) -> RawRef | None:
    """The simulator's ground truth of a sequence as an upstream input, or None
    if its session has no `<session>.groundtruth/<sequence>.h5`. Give the
    ingest stage's `raw` ref (its path is `<session>/<sequence>`), or the
    session folder and the sequence name."""
    from egopressure.synth.groundtruth import groundtruth_ref

    if raw is not None:
        session_dir, sequence = Path(raw.path).parent, raw.sequence
    if session_dir is None or sequence is None:
        return None
    try:
        return groundtruth_ref(session_dir, sequence)
    except FileNotFoundError:
        return None


def run_qa(store, ingest, sync, init, pose, shape, cfg: QaConfig, progress: Progress = NULL_PROGRESS, *,
           groundtruth: RawRef | None = None, device=None):
    """The QA stage of the sequence in `store`. ingest, sync, init, pose,
    shape: StageRefs; groundtruth: optional RawRef of the simulator's ground
    truth (`groundtruth_for`), part of the stage key when given; `device`:
    torch device (None: CUDA if available), not part of the key."""
    upstream = {"ingest": ingest, "sync": sync, "init": init, "pose": pose, "shape": shape}
    if groundtruth is not None:
        upstream["groundtruth"] = groundtruth

    def compute(out) -> None:
        _qa_stage(out, ingest, sync, init, pose, shape, groundtruth, cfg, progress, device)

    return STAGE.run(store, upstream, cfg, compute)


def _init_mesh(est: InitEstimate, layer: HandLayer) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (T, 778, 3) and keypoints (T, 21, 3) of init's MANO parameters (NaN where not finite)."""
    T = len(est)
    ok = np.isfinite(est.full_pose).all(1) & np.isfinite(est.transl).all(1) & np.isfinite(est.betas).all(1)
    v = np.full((T, 778, 3), np.nan)
    k = np.full((T, 21, 3), np.nan)
    if ok.any():
        t64 = lambda a: torch.as_tensor(a[ok], dtype=torch.float64)  # noqa: E731
        with torch.no_grad():
            o = layer(t64(est.betas), full_pose=t64(est.full_pose), transl=t64(est.transl))
        v[ok], k[ok] = o.vertices.numpy(), o.keypoints.numpy()
    return v, k


def _read_shape(path: str) -> dict:
    from egopressure.fit.shape_refinement import release_to_uv_pressure_kpa

    with h5py.File(path, "r") as f:
        d = {k: f[k][()] for k in ("has_annotation", "vertices", "joint_position", "pressure_map", "pressure_map_range")}
    d["uv_kpa"] = np.nan_to_num(release_to_uv_pressure_kpa(d["pressure_map"], d["pressure_map_range"]))
    return d


def _qa_stage(out, ingest, sync, init, pose_ref, shape_ref, groundtruth, cfg: QaConfig, progress: Progress,
              device) -> None:
    from egopressure.io.frames import SequenceFrames

    t0 = time.perf_counter()
    dev = resolve_device(device)
    pose = PoseResult.load(pose_ref)
    shape = _read_shape(shape_ref.path)
    model = load_hand_model(cfg.assets.hand_model, pose.hand_side)
    rcfg = cfg.render_config()
    objective = RenderObjective(rcfg, model, dev)
    with SequenceFrames(ingest, sync) as frames:
        kpa = np.asarray(frames.pressure_kpa(), np.float32)
        timeline_us = np.asarray(frames.os_timestamp_us)
        est = InitEstimate.load(init)
        src = ObservationSource(frames, est, rcfg, dev, cfg.assets.obstacle_boxes)
        init_v, init_k = _init_mesh(est, HandLayer(model))
        T = len(frames)
        annotated = shape["has_annotation"].astype(bool)
        usable = src.usable_views()
        todo = np.flatnonzero(usable.any(1))
        meshes = {"init": init_v, "pose": np.where(pose.has_annotation[:, None, None], pose.vertices, np.nan),
                  "shape": shape["vertices"]}
        per_view = {"L_M": {}, "L_D": {}}
        for s in STAGES:
            lm, ld = hard_render_losses(objective, src, meshes[s], todo, cfg.crop_size)
            per_view["L_M"][s], per_view["L_D"][s] = lm, ld
            progress.advance("qa stages", STAGES.index(s) + 1, len(STAGES))
        est.close()
    contact = (kpa.reshape(T, -1) > cfg.contact_threshold_kpa).any(1)
    cols: dict[str, np.ndarray] = {}
    for s in STAGES:
        cols[f"L_M_{s}"] = view_mean(per_view["L_M"][s])
        cols[f"L_D_{s}"] = view_mean(per_view["L_D"][s])
    cols["contact"] = contact.astype(np.float64)

    # pressure reprojection of the stored pressure map
    vr = VirtualPressureRenderer(objective.faces, objective.uv, objective.uv_faces, cfg.pad_supersample)
    rendered = np.zeros_like(kpa)
    idx = np.flatnonzero(annotated)
    for i in range(0, len(idx), 8):
        fr = idx[i:i + 8]
        with torch.no_grad():
            v = torch.as_tensor(shape["vertices"][fr], dtype=torch.float32, device=dev)
            tex = torch.as_tensor(shape["uv_kpa"][fr], dtype=torch.float32, device=dev)[:, None]
            rendered[fr] = vr.render(v, tex).pressure.cpu().numpy()
    pm = pressure_reprojection_metrics(rendered, kpa, cfg.contact_threshold_kpa)
    for k, v in pm.items():
        cols[f"pressure_{k}"] = np.where(annotated, v, np.nan)

    mpjpe_shape = None
    gt_summary = gt_definitions = None
    if groundtruth is not None:
        from egopressure.synth.groundtruth import load_groundtruth

        gpath = Path(groundtruth.path)
        gt = load_groundtruth(gpath.parent.with_name(gpath.parent.name[: -len(".groundtruth")]), groundtruth.sequence)
        k = match_timeline(timeline_us, gt.timeline["os_time_us"], cfg.groundtruth_max_dt_us)
        has = k >= 0
        true_v, true_faces, true_k = gt.true_surface()
        gv = np.full((T,) + true_v.shape[1:], np.nan)
        gk = np.full((T, 21, 3), np.nan)
        gv[has], gk[has] = true_v[k[has]], true_k[k[has]]
        kps = {"init": init_k, "pose": np.where(pose.has_annotation[:, None, None], pose.joints, np.nan),
               "shape": shape["joint_position"]}
        v2v = _v2v_columns(meshes, gv, true_faces, gt.hand_surface)
        for s in STAGES:
            cols[f"mpjpe_mm_{s}"] = mpjpe_mm(kps[s], gk)
            cols[f"tips_mm_{s}"] = mpjpe_mm(kps[s][:, list(TIP_KEYPOINTS)], gk[:, list(TIP_KEYPOINTS)])
            cols[f"v2v_mm_{s}"] = v2v[s]
        mpjpe_shape = cols["mpjpe_mm_shape"]
        gt_summary = {f"{m}_{s}": _nanmean(cols[f"{m}_{s}"][annotated]) for m in GROUNDTRUTH_METRICS
                      for s in STAGES}
        gt_summary["frames_matched"] = int(has.sum())
        gt_definitions = {"hand_surface": gt.hand_surface, "v2v_mm": V2V_DEFINITIONS[gt.hand_surface]}

    flags = qa_flags(cols["L_M_shape"], cols["L_D_shape"], cols["pressure_contact_iou"], annotated, mpjpe_shape, cfg)
    names = list(cols)
    f = out.h5
    f["frame_metrics"] = np.stack([cols[n] for n in names], 1).astype(np.float32)
    f["frame_metrics"].attrs["metric_names"] = names
    f["flags"] = flags
    f["flags"].attrs["bits"] = FLAG_BITS
    from egopressure.io.store import write_array

    write_array(f, "rendered_pressure_kpa", rendered, chunk_frames=8)
    table = losses_by_stages(per_view, annotated, contact)
    table["pressure"] = {k: _nanmean(cols[f"pressure_{k}"][annotated]) for k in pm}
    table["pressure"]["contact_threshold_kpa"] = cfg.contact_threshold_kpa
    if gt_summary is not None:
        table["groundtruth"] = gt_summary
        table["groundtruth_definitions"] = gt_definitions
    f.attrs["table_json"] = json.dumps(table, sort_keys=True)
    seconds = time.perf_counter() - t0
    out.metrics.update({"seconds": seconds, "frames_annotated": float(annotated.sum()),
                        "frames_flagged": float(((flags & ~np.uint8(8)) != 0).sum())})
    for metric in ("L_M", "L_D"):
        for s in STAGES:
            v = table[metric]["overall"][s]
            if v is not None:
                out.metrics[f"{metric}_{s}"] = v
    for k, v in table["pressure"].items():
        if v is not None and k != "contact_threshold_kpa":
            out.metrics[f"pressure_{k}"] = v
    for k, v in (gt_summary or {}).items():
        if v is not None:
            out.metrics[k] = float(v)
    out.summary["table"] = table
    for k, v in out.metrics.items():
        progress.metric(f"qa/{k}", v)


def _v2v_columns(meshes: dict[str, np.ndarray], true_vertices: np.ndarray, true_faces: np.ndarray,
                 hand_surface: str) -> dict[str, np.ndarray]:
    """{stage: (T,) V2V, mm} of each stage's 778 vertices against the rendered hand on the timeline
    (true_vertices (T, V, 3) m, NaN where no pulse matched), as `V2V_DEFINITIONS[hand_surface]` says:
    vertex to vertex for the fitter's model, vertex to nearest surface point for the fine hand."""
    if hand_surface == "fitter":
        return {s: v2v_mm(meshes[s], true_vertices) for s in STAGES}
    if hand_surface != "fine":
        raise ValueError(f"qa: ground truth hand_surface must be 'fine' or 'fitter', got {hand_surface!r}")
    cols = vertex_to_surface_mm([meshes[s] for s in STAGES], true_vertices, true_faces)
    return dict(zip(STAGES, cols))


def _nanmean(x: np.ndarray) -> float | None:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


__all__ = ["STAGE", "groundtruth_for", "run_qa"]
