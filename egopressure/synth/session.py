"""`simulate_session`: write a realistic raw session with exact ground truth.

Per participant (`p_001` ..) and hand, the calibration routine (flagged
`is_calibration`) and then every configured gesture become one sequence
`<participant>_<gesture>_<hand>`. For each sequence this process plans the
capture (clocks, the keyframed hand motion and its contact with the pad at
every trigger pulse and every pad frame, the tissue deformation, the pressure
grids, the head-mounted camera's poses), then a process pool renders the
trigger pulses (`egopressure.synth.frames.render_frame`) and this process
writes everything through `egopressure.io.raw_writer.RawSessionWriter`, and the
ground truth beside the session (`egopressure.synth.groundtruth`).

Errors a real rig has: the rig files (`rig/calibration.json`, the k4a blobs
or the MKVs' factory calibrations, `markers.json`) hold a calibration drawn
around the rendering cameras and markers (`SimConfig.calibration_error`,
`egopressure.synth.calibration_error`), and the recorded device and pad
timestamps carry clock drift and jitter (`SimConfig.clock_error`,
`egopressure.synth.clocks`). Images, depth, IR, pressure and the ground
truth are made with the exact cameras and clocks; the ground truth keeps
the rendering rig (`<session>.groundtruth/rendering_rig.json`).

Determinism: every random draw comes from a Generator seeded by the config's
seed and the draw's identity (participant, sequence, camera, trigger), never
by scheduling; no wall-clock time enters any file. The same config gives
byte-identical output whatever the number of workers.

Parallelism: `SimConfig.workers` spawned processes render chunks of trigger
pulses (all eight cameras of a pulse in one task, so the hand's shadows and
the head-mounted camera's background are computed once per pulse); they
import only `egopressure.synth.frames` (no torch, no hand model) and build
their sensor maps and the static cameras' backgrounds once. This process
plans the sequences, encodes depth/IR through the writer and writes the
ground truth while the workers render.
"""

from __future__ import annotations

import calendar
import json
import multiprocessing as mp
import os
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egopressure.configbase import canonical_json
from egopressure.io.raw import SequenceMeta
from egopressure.io.raw_writer import RawSessionWriter
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN, RigCalibration, rt_to_matrix
from egopressure.rig.markers import default_marker_layout
from egopressure.rig.timing import RigTiming
from egopressure.synth.calibration_error import write_rendering_rig, written_rig
from egopressure.synth.clocks import ClockErrors, SequenceClock, draw_clock_drifts, make_sequence_clock
from egopressure.synth.config import SimConfig
from egopressure.synth.frames import FrameJob, RenderContext, init_render_worker, render_chunk, render_frame
from egopressure.synth.groundtruth import GT_FORMAT, groundtruth_dir, write_sequence_groundtruth
from egopressure.synth.imaging import NoiseParams
from egopressure.synth.motion import (
    GestureSpec, Participant, build_trajectory, gesture, head_trajectory, sample_head_motion, sample_participant,
)
from egopressure.synth.rig import make_rig_calibration

RIG_NAME = "egopressure-synthetic"
SEQUENCE_SPACING_US = 60_000_000
"""OS time between the starts of consecutive sequences, µs."""


def _utc_to_us(stamp: str) -> int:
    """ISO 8601 UTC ("2026-01-15T10:00:00Z") -> µs since the epoch."""
    s = stamp.rstrip("Z").replace("T", " ")
    t = time.strptime(s[:19], "%Y-%m-%d %H:%M:%S")
    return int(calendar.timegm(t)) * 1_000_000


def _rng(cfg: SimConfig, *key: int) -> np.random.Generator:
    return np.random.default_rng([int(cfg.seed), 0x5E55, *[int(k) for k in key]])


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence of the session: who, which hand, which gesture, its index."""

    index: int
    participant_index: int
    hand_side: str
    gesture: GestureSpec
    n_frames: int
    repetitions: int

    def name(self, pid: str) -> str:
        return f"{pid}_{self.gesture.name}_{self.hand_side}"

    @property
    def is_calibration(self) -> bool:
        return self.gesture.name == "calibration_routine"


def plan_sequences(cfg: SimConfig) -> list[SequenceSpec]:
    """The session's sequences in recording order."""
    out = []
    for p in range(cfg.participants):
        for side in cfg.hands:
            names = (["calibration_routine"] if cfg.calibration else []) + list(cfg.gestures)
            for g in names:
                spec = gesture(g)
                calib = g == "calibration_routine"
                n = (cfg.calibration_frames or cfg.frames_per_sequence) if calib else cfg.frames_per_sequence
                out.append(SequenceSpec(len(out), p, side, spec, n, 1 if calib else cfg.repetitions))
    return out


class _Participant:
    """A participant's hands (models, shapes, appearance) for the main process."""

    def __init__(self, cfg: SimConfig, index: int):
        from egopressure.hand.synthetic import synthetic_hand
        from egopressure.synth.appearance import SleeveBuilder, skin_appearance
        from egopressure.synth.contact import HandRig, UVPressureSampler

        self.info: Participant = sample_participant(index, _rng(cfg, 1, index))
        self.texture = cfg.texture_of(index)
        self.hands = {}
        for side in cfg.hands:
            model = synthetic_hand(side)
            self.hands[side] = {
                "rig": HandRig(model, self.info.betas),
                "appearance": skin_appearance(model, self.info.skin_rgb, _rng(cfg, 2, index, side == "left")),
                "sleeve": SleeveBuilder(model) if cfg.forearm else None,
                "uv": UVPressureSampler(model),
            }
            if cfg.hand_surface == "fine":  # the rendered hand: egopressure.synth.fine_hand
                from egopressure.synth.fine_hand import fine_hand_assets

                self.hands[side] = fine_hand_assets(self.hands[side], model, self.info.betas)


@dataclass
class SequencePlan:
    """Everything about one sequence computed before rendering."""

    spec: SequenceSpec
    name: str
    meta: SequenceMeta
    clock: SequenceClock
    hand: object
    deformed: np.ndarray
    """(K, 778, 3) the deformed hand at every trigger pulse."""
    displacement: np.ndarray
    grid_kpa: np.ndarray
    uv_kpa: np.ndarray
    pad_kpa: np.ndarray
    pad_counts: np.ndarray
    ego_R: np.ndarray
    ego_T: np.ndarray
    penetration_m: np.ndarray


def plan_sequence(cfg: SimConfig, spec: SequenceSpec, part: _Participant, timing: RigTiming,
                  os_start_us: int, drift_ppm: dict[str, float] | None = None) -> SequencePlan:
    """Clocks, motion, contact, pressure and head poses of one sequence.
    `drift_ppm`: the session's device clock drifts (`session_clock_drifts`;
    None: drawn from `cfg` as the session draws them)."""
    from egopressure.synth.contact import PadSensor, penetration, place_hand, pressure_grid_kpa

    side = spec.hand_side
    h = part.hands[side]
    rig = h["rig"]
    name = spec.name(part.info.pid)
    ce = cfg.clock_error
    errors = ClockErrors(session_clock_drifts(cfg) if drift_ppm is None else drift_ppm, ce.camera_jitter_us,
                         ce.pad_jitter_us, _rng(cfg, 8, spec.index))
    clock = make_sequence_clock(
        _rng(cfg, 3, spec.index), timing, spec.n_frames, os_start_us, drop_prob=cfg.drop_prob,
        start_drop_range=tuple(cfg.start_drops), marker_on_ms=cfg.marker_on_ms, errors=errors)
    duration = spec.n_frames * timing.trigger_period_us / 1e6
    traj = build_trajectory(spec.gesture, side, duration, spec.repetitions, _rng(cfg, 4, spec.index),
                            pose_noise=cfg.pose_noise)
    t_frames = (clock.trigger_os_us - clock.trigger_origin_us) / 1e6
    hand = place_hand(rig, traj.sample(t_frames), spec.gesture.anchor)
    disp = np.stack([rig.deform_on_pad(v, n) for v, n in zip(hand.vertices, hand.normals)])
    deformed = hand.vertices + disp[..., None] * hand.normals
    stiff = part.info.stiffness
    grid = np.stack([pressure_grid_kpa(v, rig.faces, stiff) for v in hand.vertices])
    uv = np.stack([h["uv"].pressure_uv(v, g) for v, g in zip(deformed, grid)])
    # The pad measures the pressure applied 8 ms before each grid's OS stamp.
    t_pad = (clock.pad_pressure_time_us - clock.trigger_origin_us) / 1e6
    pad_hand = place_hand(rig, traj.sample(t_pad), spec.gesture.anchor)
    pad_kpa = np.stack([pressure_grid_kpa(v, rig.faces, stiff) for v in pad_hand.vertices])
    sensor = PadSensor(gain_noise=0.02 * cfg.pad_noise, floor_noise_prob=0.003 * cfg.pad_noise)
    prng = _rng(cfg, 5, spec.index)
    counts = np.stack([sensor.read(k, prng) for k in pad_kpa])
    head = sample_head_motion(_rng(cfg, 6, spec.index), part.info.head_position, spec.n_frames)
    palm = hand.keypoints[:, [0, 9]].mean(axis=1)
    ego_R, ego_T = head_trajectory(head, t_frames, palm)
    meta = SequenceMeta(name=name, participant=part.info.release_block(side, name), gesture=spec.gesture.name,
                        hand_side=side, repetition=spec.repetitions, is_calibration=spec.is_calibration)
    return SequencePlan(spec, name, meta, clock, hand, deformed.astype(np.float64), disp, grid, uv, pad_kpa, counts,
                        ego_R, ego_T, penetration(hand.vertices).max(axis=1))


def session_clock_drifts(cfg: SimConfig) -> dict[str, float]:
    """Clock rate errors (ppm) of the session's devices: per camera token and
    the pad (`egopressure.synth.clocks.draw_clock_drifts`), one draw per session."""
    return draw_clock_drifts(cfg.clock_error, _rng(cfg, 7))


# -- the render pool -----------------------------------------------------------------


def _pool_context():
    """"spawn" (fresh workers that import only the renderer); "fork" when the
    main module came from a file that does not exist (stdin), which spawned
    workers would try and fail to re-import."""
    import sys

    main_file = getattr(sys.modules.get("__main__"), "__file__", None)
    if main_file and not os.path.exists(main_file):
        return mp.get_context("fork")
    return mp.get_context("spawn")


class _Renderer:
    """Renders chunks of frames in order, in a process pool (or in-process)."""

    def __init__(self, ctx: RenderContext, workers: int, chunk: int = 3):
        self.ctx = ctx
        self.chunk = chunk
        self.pool = None
        self.window = max(2, 2 * workers)
        if workers > 1:
            # Spawned workers import only egopressure.synth.frames (no torch, no hand model).
            self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context(),
                                            initializer=init_render_worker, initargs=(ctx,))

    def map(self, jobs: list[FrameJob]):
        """Yield (job, frames) in the order of `jobs`."""
        chunks = [jobs[i:i + self.chunk] for i in range(0, len(jobs), self.chunk)]
        if self.pool is None:
            for c in chunks:
                for j in c:
                    yield j, render_frame(self.ctx, j)
            return
        pending: deque = deque()
        it = iter(chunks)
        for c in it:
            pending.append((c, self.pool.submit(render_chunk, c)))
            if len(pending) >= self.window:
                break
        while pending:
            c, fut = pending.popleft()
            nxt = next(it, None)
            if nxt is not None:
                pending.append((nxt, self.pool.submit(render_chunk, nxt)))
            for j, fr in zip(c, fut.result()):
                yield j, fr

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


# -- the session -------------------------------------------------------------------------


def simulate_session(out_dir: str | os.PathLike, cfg: SimConfig | None = None,
                     progress: Progress | None = None, layout: str = "frames") -> Path:
    """Write a simulated raw session to `out_dir` (docs/raw-session.md) and its
    ground truth to `<out_dir>.groundtruth/`; returns `out_dir`.

    `layout`: "frames" (frame folders) or "mkv" (one k4arecorder MKV per camera
    and sequence, `egopressure.synth.mkv`). Both hold the same frames (the
    colour JPEG bytes unchanged), device timestamps and calibration; the
    ground truth does not depend on it.

    Refuses to write into a non-empty `out_dir` or ground-truth folder (a
    half-written earlier run would mix with the new one)."""
    cfg = cfg or SimConfig()
    progress = progress or NULL_PROGRESS
    out = Path(out_dir)
    gt = groundtruth_dir(out)
    for d in (out, gt):
        if d.exists() and any(d.iterdir()):
            raise FileExistsError(f"{d}: not empty; the simulator writes a session into an empty folder")
    gt.mkdir(parents=True, exist_ok=True)
    timing = RigTiming()
    # `calib` and `markers` render everything; the rig files get the calibration error
    # (`egopressure.synth.calibration_error`), the ground truth the rendering rig.
    calib = make_rig_calibration(cfg.seed, cfg.color_scale, cfg.depth_scale, cfg.distortion)
    markers = default_marker_layout()
    written_calib, written_markers = written_rig(calib, markers, cfg.calibration_error, cfg.seed)
    writer = RawSessionWriter(out, cfg.session_id, rig_name=RIG_NAME, jpeg_quality=cfg.jpeg_quality,
                              created_utc=cfg.created_utc, layout=layout)
    devices = None
    if layout == "mkv":
        from egopressure.synth.mkv import synthetic_devices

        devices = synthetic_devices(written_calib, timing)
    writer.write_rig(written_calib, written_markers.to_json(), timing, devices)
    write_rendering_rig(gt, calib, markers, written_calib, written_markers, cfg.calibration_error)
    drifts = session_clock_drifts(cfg)
    noise = NoiseParams(cfg.color_noise, cfg.depth_noise, cfg.depth_holes, cfg.ir_noise, cfg.blur_sigma_px)
    ctx = RenderContext(calib, markers.positions.copy(), cfg.seed, noise, cfg.jpeg_quality, scene_seed=cfg.seed)
    specs = plan_sequences(cfg)
    parts: dict[int, _Participant] = {}
    renderer = _Renderer(ctx, cfg.workers)
    total_frames = sum(s.n_frames for s in specs)
    done = 0
    try:
        os0 = _utc_to_us(cfg.os_start_utc)
        for spec in specs:
            if spec.participant_index not in parts:
                parts[spec.participant_index] = _Participant(cfg, spec.participant_index)
            part = parts[spec.participant_index]
            plan = plan_sequence(cfg, spec, part, timing, os0 + spec.index * SEQUENCE_SPACING_US, drifts)
            progress.message(f"synth: {plan.name} ({spec.n_frames} frames)")
            _write_sequence(writer, plan, part, calib, renderer, cfg, gt, markers.positions,
                            lambda n: progress.advance("frames", done + n, total_frames))
            done += spec.n_frames
            progress.advance("frames", done, total_frames)
    finally:
        renderer.close()
    (gt / "participants.json").write_text(json.dumps(
        {"participants": [parts[i].info.to_json(list(cfg.hands)) for i in sorted(parts)]}, indent=2) + "\n",
        encoding="utf-8")
    # The resolved config minus `workers` (how to run, which the output does not depend on).
    (gt / "sim_config.json").write_text(canonical_json(cfg.model_dump(mode="json", exclude={"workers"})) + "\n",
                                        encoding="utf-8")
    return writer.finish()


def _write_sequence(writer: RawSessionWriter, plan: SequencePlan, part: _Participant, calib: RigCalibration,
                    renderer: _Renderer, cfg: SimConfig, gt: Path, marker_positions: np.ndarray, advance) -> None:
    clock = plan.clock
    seq = writer.sequence(plan.meta)
    seq.write_marker_log(clock.marker_log)
    seq.write_pressure(plan.pad_counts, clock.pad_recorded_us)  # the host's stamps (jitter); the truth stays in clock
    h = part.hands[plan.spec.hand_side]
    faces = h["rig"].faces
    app = h["appearance"]
    recorded = {t: set(int(k) for k in clock.cameras[t].trigger_index) for t in CAMERA_TOKENS}
    jobs = []
    for k in range(clock.n_triggers):
        cams = tuple(t for t in CAMERA_TOKENS if k in recorded[t])
        if not cams:
            continue
        if h["sleeve"] is not None:
            sv, sf = h["sleeve"].build(plan.deformed[k])
        else:
            sv, sf = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        jobs.append(FrameJob(plan.spec.index, k, part.texture, plan.deformed[k], faces, app.albedo, app.ir_albedo,
                             sv, sf, rt_to_matrix(plan.ego_R[k], plan.ego_T[k]), bool(clock.marker_lit(k)), cams))
    masks = {t: [] for t in CAMERA_TOKENS}
    mvis = {t: [] for t in CAMERA_TOKENS}
    muv = {t: [] for t in CAMERA_TOKENS}
    dev_ts = {t: dict(zip(clock.cameras[t].trigger_index.tolist(), clock.cameras[t].device_timestamp_us.tolist()))
              for t in CAMERA_TOKENS}
    for n, (job, frames) in enumerate(renderer.map(jobs)):
        for t in CAMERA_TOKENS:
            if t not in frames:
                continue
            f = frames[t]
            seq.write_frame(t, dev_ts[t][job.trigger_index], f.jpeg, f.depth_mm, f.ir)
            masks[t].append(f.mask_packed)
            mvis[t].append(f.markers_visible)
            muv[t].append(f.markers_uv)
        advance(job.trigger_index + 1)
    seq.close()
    _write_groundtruth(gt / f"{plan.name}.h5", plan, part, calib, cfg, masks, mvis, muv)


def _write_groundtruth(path: Path, plan: SequencePlan, part: _Participant, calib: RigCalibration, cfg: SimConfig,
                       masks: dict, mvis: dict, muv: dict) -> None:
    from egopressure.synth.contact import total_force_n

    clock = plan.clock
    hand = plan.hand
    K = clock.n_triggers
    force = total_force_n(plan.grid_kpa)
    attrs = {
        "format": GT_FORMAT, "sequence": plan.name, "participant": part.info.pid, "gesture": plan.spec.gesture.name,
        "hand_side": plan.spec.hand_side, "is_calibration": bool(plan.spec.is_calibration),
        "repetitions": int(plan.spec.repetitions), "texture": part.texture,
        "trigger_origin_us": int(clock.trigger_origin_us), "trigger_period_us": int(clock.trigger_period_us),
        "marker_on_index": int(clock.marker_on_index), "marker_off_index": int(clock.marker_off_index),
        "pad_sensor_delay_us": int(clock.pad_sensor_delay_us), "pad_clock_drift_ppm": float(clock.pad_drift_ppm),
    }
    timeline = {
        "trigger_index": np.arange(K, dtype=np.int64), "os_time_us": clock.trigger_os_us,
        "pad_frame": clock.pad_frame_of_trigger(), "marker_lit": clock.marker_lit(np.arange(K)),
        "contact": force > 0, "force_n": force, "penetration_m": plan.penetration_m,
        "ego_R": plan.ego_R, "ego_T": plan.ego_T,
    }
    mano = {"betas": hand.betas, "full_pose": hand.full_pose, "transl": hand.transl}
    mesh = {
        "vertices": plan.deformed.astype(np.float32), "displacement": plan.displacement.astype(np.float32),
        "normals": hand.normals.astype(np.float32), "keypoints": hand.keypoints.astype(np.float32),
        "faces": part.hands[plan.spec.hand_side]["rig"].faces,
    }
    surface = None
    if "fitter_rig" in part.hands[plan.spec.hand_side]:  # fine hand: mesh/ = the fitter's stand-in
        from egopressure.synth.fine_hand import groundtruth_groups

        mesh, surface = groundtruth_groups(hand, plan.deformed, plan.displacement, part.hands[plan.spec.hand_side])
    pressure = {
        "grid_kpa": plan.grid_kpa.astype(np.float32), "uv_kpa": plan.uv_kpa.astype(np.float32),
        "pad_pressure_time_us": clock.pad_pressure_time_us, "pad_kpa": plan.pad_kpa.astype(np.float32),
    }
    cams = {}
    for t in CAMERA_TOKENS:
        rec = clock.cameras[t]
        intr = calib[t].color
        c = {
            "trigger_index": rec.trigger_index, "os_exposure_us": rec.os_exposure_us,
            "mask": np.stack(masks[t]), "markers_visible": np.stack(mvis[t]), "markers_uv": np.stack(muv[t]),
            "dropped": rec.dropped,
            "attrs": {"device_offset_us": int(rec.device_offset_us), "n_dropped_start": int(rec.n_dropped_start),
                      "clock_drift_ppm": float(rec.drift_ppm),
                      "mask_width": int(intr.width), "mask_height": int(intr.height)},
        }
        if t == EGO_TOKEN:
            c["ego_R"] = plan.ego_R[rec.trigger_index]
            c["ego_T"] = plan.ego_T[rec.trigger_index]
        cams[t] = c
    write_sequence_groundtruth(path, attrs, timeline, mano, mesh, pressure, cams, surface=surface)


__all__ = ["SequencePlan", "SequenceSpec", "plan_sequence", "plan_sequences", "session_clock_drifts",
           "simulate_session"]
