"""Annotated stores from the rig simulator's ground truth: the ground-truth
stand-in for the pipeline's own `shape` stage (pose optimisation + shape
refinement), for tests and for benchmarks' labelled ground-truth variants.

`publish_groundtruth_annotation(store, session_dir, sync)` writes the `shape`
stage layout (docs/store-layout.md, the release's annotation fields) from the
exact simulated hand of every sync timeline frame, and says so: the stage file
carries `annotation_source = "simulator ground truth ..."`, its stage
definition is `GT_SHAPE_STAGE` (version "gt-1"), and datasets built on it
report the source. Nothing else in the platform writes a `shape` stage from
ground truth.

Per timeline frame t (the sync timeline's trigger index k, checked against
the ground truth's OS time):

- vertices: the deformed surface (LBS + transl + displacement x normals),
  joint_position: the 21 keypoints of the undeformed LBS mesh (as the
  simulator defines them), betas (the participant's), full_pose, transl,
  normals, displacement: as simulated;
- visible_vertices (7, 778): a vertex is visible in a static view where it
  projects inside the image and its camera depth is within `visibility_tol_m`
  of the z-buffer rendered with `egopressure.render` (pinhole, no distortion);
- pressure_map / pressure_map_range: the simulator's UV pressure (kPa ->
  counts), normalised by its maximum: range = [min, max] counts.

`build_groundtruth_workspace` runs ingest, sync and head tracking (the real
stages, library functions) and the ground-truth annotation for every sequence
of a simulated session; `simulate_annotated_workspace` simulates the session
first (cached on the simulator config).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
from egopressure.configbase import ConfigBase, canonical_json, content_hash
from egopressure.io.release_schema import ShapeAnnotation, write_shape_annotation
from egopressure.io.store import SequenceStore, StageWriter, Workspace, sequence_id
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import STATIC_TOKENS, RigCalibration
from egopressure.rig.pad import kpa_to_counts
from egopressure.stages.contract import StageDef, StageRef, StageResult
from egopressure.synth.groundtruth import groundtruth_ref

GT_ANNOTATION_SOURCE = ("simulator ground truth (egopressure.synth.groundtruth via egopressure.synth.gt_store); "
                        "not the pipeline's annotation")
class GroundTruthAnnotationConfig(ConfigBase):
    """How the ground-truth annotation is derived (part of its stage key)."""

    visibility_tol_m: float = 0.004
    """A vertex is visible where its depth is within this of the rendered z-buffer, metres."""
    source: str = "synth-groundtruth"
    """Always the simulator's ground truth (a label in the stage config)."""


GT_SHAPE_STAGE = StageDef("shape", code=__name__, version="gt-1")


def _uv_pressure_map(uv_kpa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 224, 224) kPa -> normalised map (T, 224, 224) and range (T, 2) counts."""
    counts = kpa_to_counts(np.maximum(uv_kpa, 0)).astype(np.float32)
    hi = counts.reshape(len(counts), -1).max(axis=1)
    lo = counts.reshape(len(counts), -1).min(axis=1)
    scale = np.where(hi > 0, hi, 1.0).astype(np.float32)
    return (counts / scale[:, None, None]).astype(np.float32), np.stack([lo, hi], 1).astype(np.float32)


def visible_vertices(vertices: np.ndarray, faces: np.ndarray, calibration: RigCalibration,
                     tol_m: float = 0.004) -> np.ndarray:
    """(T, 7, 778) bool per static view: the vertex projects inside the image and
    is within `tol_m` of the z-buffer (vertices (T, 778, 3) metres, world).

    The z-buffer is the simulator's own numpy rasterizer (`egopressure.synth.raster`,
    pinhole projection without distortion): ground truth stays on the
    simulator's side, independent of `egopressure.render`."""
    from egopressure.rig.camera import transform_points
    from egopressure.synth.raster import grid_samples, rasterize

    faces = np.asarray(faces, np.int64)
    out = np.zeros((len(vertices), len(STATIC_TOKENS), vertices.shape[1]), bool)
    samples = {}
    for vi, token in enumerate(STATIC_TOKENS):
        cam = calibration[token]
        intr = cam.color
        key = (intr.height, intr.width)
        if key not in samples:
            samples[key] = grid_samples(intr.height, intr.width)
        for t, v in enumerate(np.asarray(vertices, np.float64)):
            pc = transform_points(cam.R, cam.T, v)
            z = pc[:, 2]
            uv = pc[:, :2] / np.where(z > 1e-6, z, 1.0)[:, None] * [intr.fx, intr.fy] + [intr.cx, intr.cy]
            fr = rasterize(samples[key], uv, uv, z, faces)
            col, row = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
            inside = (col >= 0) & (col < intr.width) & (row >= 0) & (row < intr.height) & (z > 0)
            zb = np.full(len(v), -np.inf)
            zb[inside] = fr.depth[row[inside], col[inside]]
            out[t, vi] = inside & (z <= zb + tol_m)
    return out


def groundtruth_annotation(session_dir: str | os.PathLike, sequence: str, sync_h5: h5py.File,
                           calibration: RigCalibration, visibility_tol_m: float = 0.004) -> ShapeAnnotation:
    """The ground truth on the sync timeline (see the module docstring)."""
    from egopressure.synth.groundtruth import load_groundtruth

    gt = load_groundtruth(session_dir, sequence)
    os_us = sync_h5["timeline/os_timestamp_us"][()]
    k = sync_h5["timeline/trigger_index"][()]
    gt_os = gt.timeline["os_time_us"]
    if k.min() < 0 or k.max() >= gt.n_frames:
        raise ValueError(f"{sequence}: sync trigger indices {k.min()}..{k.max()} outside the ground truth's "
                         f"0..{gt.n_frames - 1}")
    period = int(gt.attrs["trigger_period_us"])
    err = np.abs(gt_os[k] - os_us)
    if err.max() > period / 2:
        raise ValueError(f"{sequence}: sync timeline and ground truth disagree by {err.max()} us at frame "
                         f"{int(err.argmax())}; the sync stage's trigger indices do not match the simulation")
    n = len(k)
    mesh, mano, pres = gt.mesh, gt.mano, gt.pressure
    pmap, prange = _uv_pressure_map(pres["uv_kpa"][k])
    verts = mesh["vertices"][k].astype(np.float32)
    return ShapeAnnotation(
        has_annotation=np.ones(n, bool), hand_side=str(gt.attrs["hand_side"]),
        vertices=verts, joint_position=mesh["keypoints"][k].astype(np.float32),
        betas=np.repeat(np.asarray(mano["betas"], np.float32)[None], n, 0),
        full_pose=mano["full_pose"][k].astype(np.float32), transl=mano["transl"][k].astype(np.float64),
        normals=mesh["normals"][k].astype(np.float32), displacement=mesh["displacement"][k].astype(np.float32),
        visible_vertices=visible_vertices(verts, mesh["faces"], calibration, visibility_tol_m),
        pressure_map=pmap, pressure_map_range=prange, attrs={"annotation_source": GT_ANNOTATION_SOURCE})


def publish_groundtruth_annotation(store: SequenceStore, session_dir: str | os.PathLike, ingest: StageRef,
                                   sync: StageRef, visibility_tol_m: float = 0.004,
                                   progress: Progress = NULL_PROGRESS) -> StageResult:
    """Publish the `shape` stage of `store` from the simulator's ground truth
    (labelled as such, see the module docstring)."""
    from egopressure.io.ingest import IngestedSequence

    gt = groundtruth_ref(session_dir, store.sequence)
    cfg = GroundTruthAnnotationConfig(visibility_tol_m=visibility_tol_m)

    def compute(out: StageWriter) -> None:
        with IngestedSequence(ingest.path) as ing, h5py.File(sync.path, "r") as s:
            ann = groundtruth_annotation(session_dir, store.sequence, s, ing.calibration, visibility_tol_m)
        write_shape_annotation(out.h5, ann)
        out.h5.attrs["annotation_source"] = GT_ANNOTATION_SOURCE
        out.h5.attrs["groundtruth_file"] = gt.path
        out.metrics["annotated_frames"] = int(ann.has_annotation.sum())
        out.metrics["contact_frames"] = int((ann.pressure_map_range[:, 1] > 0).sum())
        out.summary["annotation_source"] = GT_ANNOTATION_SOURCE
        progress.message(f"{store.id}: shape stage from simulator ground truth ({len(ann)} frames)")

    return GT_SHAPE_STAGE.run(store, {"ingest": ingest, "sync": sync, "groundtruth": gt}, cfg, compute)


def build_groundtruth_workspace(session_dir: str | os.PathLike, workspace: str | os.PathLike,
                                sequences: list[str] | None = None, include_calibration: bool = False,
                                progress: Progress = NULL_PROGRESS) -> list[str]:
    """Run ingest, sync and head tracking (the real stages, default configs)
    and the ground-truth `shape` stage for the sequences of a simulated
    session (`sequences`: bare names), under `store/<session>/`; returns the
    sequence ids `<session>/<sequence>`. Stages whose output is current are
    not recomputed."""
    from egopressure.io.ingest import IngestConfig
    from egopressure.io.raw import read_raw_session
    from egopressure.stages.ingest import raw_ref, run_ingest
    from egopressure.stages.sync import run_sync
    from egopressure.stages.tracking import run_tracking
    from egopressure.sync.config import SyncConfig
    from egopressure.tracking.config import TrackingConfig

    session = read_raw_session(session_dir)
    ws = Workspace(workspace)
    names = []
    for name, seq in session.sequences.items():
        if sequences is not None and name not in sequences:
            continue
        if seq.meta.is_calibration and not include_calibration:
            continue
        store = ws.sequence(sequence_id(session.session_id, name))
        i = run_ingest(store, raw_ref(session, name), IngestConfig(), session)
        s = run_sync(store, i.ref, SyncConfig())
        run_tracking(store, i.ref, s.ref, TrackingConfig())
        publish_groundtruth_annotation(store, session_dir, i.ref, s.ref, progress=progress)
        names.append(store.id)
        progress.message(f"ground-truth store: {store.id}")
    return names


def simulate_annotated_workspace(workdir: str | os.PathLike, sim_cfg, progress: Progress = NULL_PROGRESS
                                 ) -> tuple[Workspace, Path]:
    """Simulate `sim_cfg` (an `egopressure.synth.config.SimConfig`) under
    `workdir/sim-<hash>/` unless it is there already, and build its
    ground-truth workspace; returns (workspace, session folder)."""
    from egopressure.synth.session import simulate_session

    key = content_hash(canonical_json(sim_cfg.model_dump(mode="json", exclude={"workers"})))[:12]
    base = Path(workdir) / f"sim-{key}"
    session = base / "session"
    if not (session / "COMPLETE").is_file():
        import shutil

        for d in (session, base / "session.groundtruth"):
            shutil.rmtree(d, ignore_errors=True)
        base.mkdir(parents=True, exist_ok=True)
        progress.message(f"simulating {sim_cfg.participants} participant(s) into {session}")
        simulate_session(session, sim_cfg, progress)
        (base / "sim_config.json").write_text(json.dumps(sim_cfg.model_dump(mode="json"), indent=2))
    ws = Workspace(base / "workspace")
    build_groundtruth_workspace(session, ws.root, progress=progress)
    return ws, session


def benchmark_sim_config(participants: int, gestures: tuple[str, ...], frames: int, seed: int = 0, workers: int = 2):
    """The simulated dataset of the learning benchmarks: `participants` x both
    hands x `gestures`, `frames` trigger pulses each, no calibration sequence
    (the simulator's "tiny" rig preset)."""
    from egopressure.synth.config import sim_preset

    return sim_preset("tiny", participants=participants, hands=("right", "left"), gestures=tuple(gestures),
                      frames_per_sequence=frames, calibration=False, repetitions=1, seed=seed, workers=workers)


def benchmark_workspace(workdir: str | os.PathLike, workspace: str | os.PathLike | None, participants: int,
                        gestures: tuple[str, ...], frames: int, seed: int = 0,
                        progress: Progress = NULL_PROGRESS) -> Workspace:
    """The learning benchmarks' data: `workspace` if given (any annotated
    workspace), else the `benchmark_sim_config` dataset simulated (once) under
    `workdir` with its ground-truth annotation."""
    if workspace:
        return Workspace(workspace)
    sim = benchmark_sim_config(participants, tuple(gestures), frames, seed)
    return simulate_annotated_workspace(workdir, sim, progress)[0]


__all__ = ["GT_ANNOTATION_SOURCE", "GT_SHAPE_STAGE", "benchmark_sim_config", "benchmark_workspace", "build_groundtruth_workspace", "groundtruth_annotation",
           "publish_groundtruth_annotation", "simulate_annotated_workspace", "visible_vertices"]
