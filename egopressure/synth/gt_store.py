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
first (cached on the simulator config, `simulated_session`).

The same raw session can be annotated twice: by the pipeline
(`flows.build_dataset`, whose sessions `simulated_session` simulates) and by
this module (`build_groundtruth_workspace(session, workspace,
pipeline_config=cfg)`, with the ingest, sync and tracking sections the pipeline
ran, so both workspaces hold the same timelines). Benchmarks train on either
and evaluate against the ground-truth one.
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
from egopressure.synth.groundtruth import groundtruth_dir, groundtruth_ref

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
    from egopressure.synth.calibration_error import load_rendering_rig

    gt = groundtruth_ref(session_dir, store.sequence)
    cfg = GroundTruthAnnotationConfig(visibility_tol_m=visibility_tol_m)

    def compute(out: StageWriter) -> None:
        with h5py.File(sync.path, "r") as s:
            # visibility in the cameras the images were rendered with, not the session's written calibration
            ann = groundtruth_annotation(session_dir, store.sequence, s, load_rendering_rig(session_dir).calibration,
                                         visibility_tol_m)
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
                                progress: Progress = NULL_PROGRESS, pipeline_config=None) -> list[str]:
    """Run ingest, sync and head tracking (the real stages) and the
    ground-truth `shape` stage for the sequences of a simulated session
    (`sequences`: bare names), under `store/<session>/`; returns the sequence
    ids `<session>/<sequence>`. Stages whose output is current are not
    recomputed.

    `pipeline_config` (an `egopressure.config.PipelineConfig`): take the
    ingest, sync and tracking sections from it, those of the pipeline run
    that annotated the same session (`flows.build_dataset`), so both
    workspaces hold the same timelines and head poses; None: the defaults."""
    from egopressure.io.ingest import IngestConfig
    from egopressure.io.raw import read_raw_session
    from egopressure.stages.ingest import raw_ref, run_ingest
    from egopressure.stages.sync import run_sync
    from egopressure.stages.tracking import run_tracking
    from egopressure.sync.config import SyncConfig
    from egopressure.tracking.config import TrackingConfig

    if not (Path(session_dir) / "session.json").is_file():
        raise FileNotFoundError(f"build_groundtruth_workspace: {session_dir}: no session.json (not a raw session)")
    if not groundtruth_dir(session_dir).is_dir():
        raise FileNotFoundError(f"build_groundtruth_workspace: {groundtruth_dir(session_dir)}: no simulator ground "
                                f"truth beside the session (only simulated sessions have one)")
    if pipeline_config is None:
        ingest_cfg, sync_cfg, tracking_cfg = IngestConfig(), SyncConfig(), TrackingConfig()
    else:
        ingest_cfg, sync_cfg, tracking_cfg = (pipeline_config.section(n) for n in ("ingest", "sync", "tracking"))
    session = read_raw_session(session_dir)
    ws = Workspace(workspace)
    names = []
    for name, seq in session.sequences.items():
        if sequences is not None and name not in sequences:
            continue
        if seq.meta.is_calibration and not include_calibration:
            continue
        store = ws.sequence(sequence_id(session.session_id, name))
        i = run_ingest(store, raw_ref(session, name), ingest_cfg, session)
        s = run_sync(store, i.ref, sync_cfg)
        run_tracking(store, i.ref, s.ref, tracking_cfg)
        publish_groundtruth_annotation(store, session_dir, i.ref, s.ref, progress=progress)
        names.append(store.id)
        progress.message(f"ground-truth store: {store.id}")
    return names


def sim_key(sim_cfg) -> str:
    """12 hex digits of the simulator config's content hash (`workers` left
    out: the output does not depend on it): the cache key of a simulation."""
    return content_hash(canonical_json(sim_cfg.model_dump(mode="json", exclude={"workers"})))[:12]


def simulated_session(workdir: str | os.PathLike, sim_cfg, progress: Progress = NULL_PROGRESS) -> Path:
    """The raw session of `sim_cfg` (an `egopressure.synth.config.SimConfig`),
    simulated under `workdir/sim-<sim_key>/session` (its ground truth beside
    it, in `session.groundtruth`) unless a complete one is there already."""
    from egopressure.synth.session import simulate_session

    base = Path(workdir) / f"sim-{sim_key(sim_cfg)}"
    session = base / "session"
    if not (session / "COMPLETE").is_file():
        import shutil

        for d in (session, base / "session.groundtruth"):
            shutil.rmtree(d, ignore_errors=True)
        base.mkdir(parents=True, exist_ok=True)
        progress.message(f"simulating {sim_cfg.participants} participant(s) into {session}")
        simulate_session(session, sim_cfg, progress)
        (base / "sim_config.json").write_text(json.dumps(sim_cfg.model_dump(mode="json"), indent=2))
    return session


def simulate_annotated_workspace(workdir: str | os.PathLike, sim_cfg, progress: Progress = NULL_PROGRESS
                                 ) -> tuple[Workspace, Path]:
    """Simulate `sim_cfg` (an `egopressure.synth.config.SimConfig`) under
    `workdir/sim-<hash>/` unless it is there already (`simulated_session`),
    and build its ground-truth workspace; returns (workspace, session folder)."""
    session = simulated_session(workdir, sim_cfg, progress)
    ws = Workspace(session.parent / "workspace")
    build_groundtruth_workspace(session, ws.root, progress=progress)
    return ws, session


def benchmark_sim_config(participants: int, gestures: tuple[str, ...], frames: int, seed: int = 0, workers: int = 2,
                         calibration: bool = False, hands: tuple[str, ...] = ("right", "left"),
                         calibration_frames: int | None = None, session_id: str | None = None):
    """The simulated dataset of the learning benchmarks: `participants` x
    `hands` x `gestures`, `frames` trigger pulses each (the simulator's "tiny"
    rig preset); with `calibration` each participant and hand records the
    calibration routine first (`calibration_frames` pulses, None: `frames`),
    which the pipeline's β-calibration needs (`flows.build_dataset`)."""
    from egopressure.synth.config import sim_preset

    extra = {"session_id": session_id} if session_id else {}
    return sim_preset("tiny", participants=participants, hands=tuple(hands), gestures=tuple(gestures),
                      frames_per_sequence=frames, calibration=calibration, calibration_frames=calibration_frames,
                      repetitions=1, seed=seed, workers=workers, **extra)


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


def groundtruth_evaluation_data(train_sequences: list, gt_sequences: list, data_cfg=None, split_cfg=None):
    """A benchmark's splits for a model trained on any annotation and scored
    against the ground truth: train and validation datasets from
    `train_sequences` (e.g. the pipeline's stores), the test dataset from
    `gt_sequences`, the ground-truth stores of the same raw sequences
    (`build_groundtruth_workspace` on the sessions the pipeline processed).
    Both lists are `egopressure.learn.datasets.AnnotatedSequence`s; they must
    name the same sequences (ids `<session>/<sequence>`) and so split into the
    same participants. Returns an `egopressure.learn.datasets.BenchmarkData`
    whose `test` is the ground truth's (crops, keypoints, meshes and UV
    targets from the simulator), `key` covers both, and
    `annotation_sources` names the training sequences' sources."""
    from dataclasses import replace

    from egopressure.learn.datasets import build_datasets

    names = sorted(s.shape.id for s in train_sequences)
    gt_names = sorted(s.shape.id for s in gt_sequences)
    if names != gt_names:
        raise ValueError(f"groundtruth_evaluation_data: the training and ground-truth sequences differ: only in the "
                         f"training set {sorted(set(names) - set(gt_names))}, only in the ground truth "
                         f"{sorted(set(gt_names) - set(names))}")
    not_gt = [s.shape.id for s in gt_sequences if not is_groundtruth_shape(s.shape.path)]
    if not_gt:
        raise ValueError(f"groundtruth_evaluation_data: gt_sequences {not_gt} have no ground-truth shape stage "
                         f"(annotation_source {GT_ANNOTATION_SOURCE!r}, egopressure.synth.gt_store)")
    train = build_datasets(train_sequences, data_cfg, split_cfg)
    gt = build_datasets(gt_sequences, data_cfg, split_cfg)
    if gt.split != train.split:
        raise ValueError(f"groundtruth_evaluation_data: participant splits differ: {train.split} vs {gt.split}")
    for ds in (train.test, gt.train, gt.val):
        if ds is not None:
            ds.close()
    key = content_hash(f"train={train.key}|test={gt.key}")
    return replace(train, test=gt.test, key=key)


def is_groundtruth_shape(shape_path: str | os.PathLike) -> bool:
    """True when the `shape` stage file at `shape_path` is this module's
    ground-truth annotation (its `annotation_source` attribute), False for
    the pipeline's own (which has no such attribute)."""
    with h5py.File(shape_path, "r") as f:
        src = f.attrs.get("annotation_source", "")
    return (src.decode() if isinstance(src, bytes) else str(src)) == GT_ANNOTATION_SOURCE


def annotation_errors(sequences: list, gt_sequences: list) -> dict[str, float | str]:
    """How far an annotation (`sequences`, e.g. the pipeline's) is from the
    ground truth of the same sequences (`gt_sequences`, this module's
    ground-truth stores), over the frames both annotate: "mpjpe_mm" (mean
    joint position error over the 21 keypoints), "v2v_mm" (mean error of the
    778 annotated vertices), millimetres, "frames" (frames compared) and
    "v2v_definition" (`egopressure.qa.metrics.V2V_DEFINITIONS`). Sequences
    are matched by id.

    Measured against what the simulator rendered (`SequenceGroundTruth.true_surface`,
    read through the ground-truth store's `groundtruth_file`): for a session
    that rendered the fitter's model, the ground-truth store's own keypoints
    and vertices, vertex i against vertex i; for the fine hand
    (`hand_surface` "fine"), its keypoints (tips: the nail-tip points) and
    the distance of each annotated vertex to the nearest point of the fine
    surface (the store's 778-vertex mesh is only a stand-in there). A
    ground-truth store without a `groundtruth_file` attribute is compared as
    a fitter one. The "v2v_definition" is "mixed: ..." when both kinds of
    session are given."""
    from egopressure.io.release_schema import read_shape_annotation
    from egopressure.qa.metrics import V2V_DEFINITIONS, vertex_to_surface_mm

    gt_by_id = {s.shape.id: s for s in gt_sequences}
    missing = sorted(s.shape.id for s in sequences if s.shape.id not in gt_by_id)
    if missing:
        raise ValueError(f"annotation_errors: no ground truth for {missing}")
    joint_err, vert_err, kinds = [], [], set()
    for s in sequences:
        gs = gt_by_id[s.shape.id]
        a, g = read_shape_annotation(s.shape.path), read_shape_annotation(gs.shape.path)
        if len(a) != len(g):
            raise ValueError(f"annotation_errors: {s.shape.id}: {len(a)} annotated frames vs {len(g)} in the ground "
                             f"truth (different sync timelines)")
        both = a.has_annotation & g.has_annotation
        fine = _fine_truth(gs)
        if fine is None:
            kinds.add("fitter")
            joint_err.append(np.linalg.norm(a.joint_position[both] - g.joint_position[both], axis=-1).mean(axis=-1))
            vert_err.append(np.linalg.norm(a.vertices[both] - g.vertices[both], axis=-1).mean(axis=-1))
            continue
        kinds.add("fine")
        true_v, faces, true_k = fine
        if len(true_v) != len(a):
            raise ValueError(f"annotation_errors: {s.shape.id}: {len(a)} annotated frames vs {len(true_v)} "
                             f"ground-truth frames on the ground-truth store's sync timeline")
        joint_err.append(np.linalg.norm(a.joint_position[both] - true_k[both], axis=-1).mean(axis=-1))
        fitted = np.asarray(a.vertices[both], np.float64)
        vert_err.append(vertex_to_surface_mm([fitted], true_v[both], faces)[0] / 1000.0)
    j = np.concatenate(joint_err) if joint_err else np.zeros(0)
    v = np.concatenate(vert_err) if vert_err else np.zeros(0)
    if len(kinds) == 1:
        definition = V2V_DEFINITIONS[kinds.pop()]
    else:  # none (no sequences) or both kinds
        definition = "mixed: " + "; ".join(f"{k} sessions: {V2V_DEFINITIONS[k]}" for k in sorted(kinds))
    return {"mpjpe_mm": float(1000 * j.mean()) if len(j) else float("nan"),
            "v2v_mm": float(1000 * v.mean()) if len(v) else float("nan"), "frames": float(len(j)),
            "v2v_definition": definition}


def _fine_truth(gt_sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The fine hand's truth on the ground-truth store's sync timeline: (vertices (T, Vf, 3) m, faces,
    keypoints (T, 21, 3) m) when the store's session rendered the fine hand, else None."""
    from egopressure.synth.groundtruth import load_groundtruth

    with h5py.File(gt_sequence.shape.path, "r") as f:
        gfile = f.attrs.get("groundtruth_file")
    if gfile is None:  # not written by publish_groundtruth_annotation: compare with the store's own annotation
        return None
    gpath = Path(gfile.decode() if isinstance(gfile, bytes) else str(gfile))
    if not gpath.is_file():
        raise FileNotFoundError(f"annotation_errors: {gt_sequence.shape.path}: its groundtruth_file {gpath} is missing "
                                f"(needed to tell a fine-hand session from a fitter one)")
    with h5py.File(gpath, "r") as f:
        surface = f.attrs.get("hand_surface", "fitter")
    if (surface.decode() if isinstance(surface, bytes) else str(surface)) != "fine":
        return None
    gt = load_groundtruth(gpath.parent.with_name(gpath.parent.name[: -len(".groundtruth")]), gpath.stem)
    with h5py.File(gt_sequence.sync.path, "r") as f:
        k = f["timeline/trigger_index"][()]
    v, faces, kp = gt.true_surface()
    return np.asarray(v[k], np.float64), faces, np.asarray(kp[k], np.float64)


__all__ = ["GT_ANNOTATION_SOURCE", "GT_SHAPE_STAGE", "benchmark_sim_config", "benchmark_workspace",
           "annotation_errors", "build_groundtruth_workspace", "groundtruth_annotation", "groundtruth_evaluation_data",
           "is_groundtruth_shape", "publish_groundtruth_annotation", "sim_key",
           "simulate_annotated_workspace", "simulated_session", "visible_vertices"]
