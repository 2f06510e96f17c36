"""Annotation benchmark: the whole annotation (init + pose + shape) of one
sequence of a simulated session, on the real upstream stages.

    .venv/bin/python benchmarks/annotate.py [--session DIR] [--sim-preset demo]
        [--sequence index_press_high] [--init real|groundtruth] [--device cpu|cuda]
        [--threads 2] [--repeats 1] [--set SECTION.KEY=VALUE ...]

By default it simulates (once, into `out/bench/annotate/<preset>-session`) the
demo session, the same preset `make demo` processes (colour 1280 x 720 scaled
0.5, 7 static views), picks one annotated sequence (`--sequence`, a substring
of its name; default index_press_high) and the β-calibration sequence of its
participant and hand, and runs every stage as a plain function into a fresh
store, at the workspace defaults (`egopressure/configs/default.yaml`):

    ingest, sync, init              both sequences
    calibration                     the calibration sequence
    pose, shape, qa                 the annotated sequence

Headline: wall seconds per annotated frame of init + pose + shape of the
annotated sequence, one sequence on this machine's cores (`--threads` torch
threads, default 2), with the process CPU seconds beside it. The
calibration (its sequence's init and the β fit) is per participant and hand,
shared by all their sequences; it is printed on its own and as the figure
with it amortized over this one sequence (an upper bound: a participant
records several).

Also printed: a breakdown by stage and by hot spot (the stages' own
`seconds_<phase>` timers: ONNX inference, GrabCut, the depth fits,
rasterization, observations, collisions, the virtual pressure render), and
the QA figures the run reached (L_M and L_D at each stage, tips / MPJPE /
V2V vs the simulator's ground truth, pressure reprojection).

`--init groundtruth` is the ground-truth stand-in variant (labelled so in the
output): sync from the simulator's timeline and init from its ground truth
with HaMeR-like noise (`tests/fit/sim_setup.py`), then the real calibration,
pose, shape and QA. It isolates the fitting stages; the headline variant is
`--init real`.

The last line is one JSON object (units in the key names). Results are in
docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # _stages (also when imported by the tests)
from _stages import INIT_MODES, Clock, run_upstream  # noqa: E402

HOT_SPOTS = {
    # (stage, the stage's seconds_<phase> metric) -> label
    ("init", "seconds_regressor"): "init: regressor ONNX",
    ("init", "seconds_segmenter"): "init: segmenter ONNX",
    ("init", "seconds_keying"): "init: keying + boxes",
    ("init", "seconds_grabcut"): "init: GrabCut",
    ("init", "seconds_clouds"): "init: depth clouds",
    ("init", "seconds_keypoint_fit"): "init: keypoint fit",
    ("init", "seconds_depth_rigid"): "init: rigid depth fit",
    ("init", "seconds_depth_articulated"): "init: articulated depth fit",
    ("init", "seconds_collisions"): "init: collisions (in the articulated fit)",
    ("pose", "seconds_render"): "pose: rasterization",
    ("pose", "seconds_observations"): "pose: observations",
    ("pose", "seconds_collisions"): "pose: collisions",
    ("shape", "seconds_render"): "shape: rasterization",
    ("shape", "seconds_pressure_render"): "shape: virtual pressure render",
    ("shape", "seconds_observations"): "shape: observations",
    ("shape", "seconds_collisions"): "shape: collisions",
}
QA_FIGURES = ["L_M_init", "L_M_pose", "L_M_shape", "L_D_init", "L_D_pose", "L_D_shape", "tips_mm_init",
              "tips_mm_pose", "tips_mm_shape", "mpjpe_mm_shape", "v2v_mm_shape", "pressure_mae_kpa",
              "pressure_contact_iou", "pressure_volumetric_iou"]


def simulated_session(path: Path, preset: str) -> Path:
    from egopressure.synth import sim_preset, simulate_session

    if (path / "COMPLETE").is_file():
        return path
    shutil.rmtree(path, ignore_errors=True)
    shutil.rmtree(Path(str(path) + ".groundtruth"), ignore_errors=True)
    return simulate_session(path, sim_preset(preset))


def pick_sequences(session, pattern: str) -> tuple[str, str]:
    """(the annotated sequence matching `pattern`, its calibration sequence)."""
    from egopressure.fit.calibration import calibration_plan

    plan = calibration_plan({n: s.meta for n, s in session.sequences.items()})
    names = [n for n in session.sequences if plan[n] != n and pattern in n]
    if not names:
        raise SystemExit(f"--sequence {pattern!r}: no annotated sequence of {session.dir} matches "
                         f"(sequences: {sorted(session.sequences)})")
    name = sorted(names)[0]
    if plan[name] is None:
        raise SystemExit(f"{name}: its participant and hand have no calibration sequence")
    return name, plan[name]


def run_once(session_dir: Path, store_root: Path, target: str, cal: str, init_mode: str, cfg, device: str) -> dict:
    """Fresh store -> every stage of `cal` and `target`; timings, stage metrics."""
    from egopressure.io.store import SequenceStore
    from egopressure.stages.calibration import run_calibration
    from egopressure.stages.contract import StageRef
    from egopressure.stages.pose import run_pose
    from egopressure.stages.qa import groundtruth_for, run_qa
    from egopressure.stages.shape import run_shape

    clock = Clock()
    refs: dict[tuple[str, str], StageRef] = {}
    metrics: dict[tuple[str, str], dict] = {}

    def record(name, stage, result):
        refs[name, stage] = result.ref
        metrics[name, stage] = dict(result.metrics)

    stores: dict[str, SequenceStore] = {}
    for n, u in run_upstream(session_dir, store_root, [cal, target], init_mode, cfg, clock).items():
        stores[n] = u.store
        refs[n, "ingest"], refs[n, "sync"], refs[n, "init"] = u.ingest, u.sync, u.init
        for stage, m in u.metrics.items():
            metrics[n, stage] = m
    R = lambda n, s: refs[n, s]  # noqa: E731
    record(cal, "calibration", clock.run("calibration", lambda: run_calibration(
        stores[cal], R(cal, "ingest"), R(cal, "sync"), R(cal, "init"), cfg.calibration, device=device)))
    t, st = target, stores[target]
    record(t, "pose", clock.run("pose", lambda: run_pose(st, R(t, "ingest"), R(t, "sync"), R(t, "init"),
                                                         R(cal, "calibration"), cfg.pose, device=device)))
    record(t, "shape", clock.run("shape", lambda: run_shape(st, R(t, "ingest"), R(t, "sync"), R(t, "init"),
                                                            R(t, "pose"), cfg.shape, device=device)))
    gt = groundtruth_for(session_dir=session_dir, sequence=t)
    record(t, "qa", clock.run("qa", lambda: run_qa(st, R(t, "ingest"), R(t, "sync"), R(t, "init"), R(t, "pose"),
                                                   R(t, "shape"), cfg.qa, groundtruth=gt, device=device)))
    return {"clock": clock, "metrics": metrics}


def summarize(r: dict, target: str, cal: str, init_mode: str) -> dict:
    """One run's figures (the JSON keys)."""
    c, m = r["clock"], r["metrics"]
    frames = m[target, "pose"]["frames_annotated"]
    init_w = c.wall.get(f"{target}/init", 0.0)
    init_c = c.cpu.get(f"{target}/init", 0.0)
    out = {"annotated_frames": frames, "calibration_frames": m[cal, "calibration"]["frames_fitted"]}
    for st, w, cp in (("init", init_w, init_c), ("pose", c.wall["pose"], c.cpu["pose"]),
                      ("shape", c.wall["shape"], c.cpu["shape"])):
        out[f"{st}_s_per_frame_wall"] = w / max(frames, 1)
        out[f"{st}_s_per_frame_cpu"] = cp / max(frames, 1)
    out["annotation_s_per_frame_wall"] = sum(out[f"{s}_s_per_frame_wall"] for s in ("init", "pose", "shape"))
    out["annotation_s_per_frame_cpu"] = sum(out[f"{s}_s_per_frame_cpu"] for s in ("init", "pose", "shape"))
    out["pose_shape_s_per_frame_wall"] = out["pose_s_per_frame_wall"] + out["shape_s_per_frame_wall"]
    out["pose_shape_frames_per_s"] = 1.0 / max(out["pose_shape_s_per_frame_wall"], 1e-9)
    cal_w = c.wall.get(f"{cal}/init", 0.0) + c.wall["calibration"]
    out["calibration_s_wall"] = cal_w
    out["annotation_with_calibration_s_per_frame_wall"] = out["annotation_s_per_frame_wall"] + cal_w / max(frames, 1)
    out["sync_s_wall"] = c.wall.get(f"{target}/sync", 0.0)
    out["ingest_s_wall"] = c.wall.get(f"{target}/ingest", 0.0)
    out["qa_s_wall"] = c.wall["qa"]
    for (st, key), _ in HOT_SPOTS.items():
        v = m.get((target, st), {}).get(key)
        if v is not None:
            out[f"{st}_{key}_per_frame"] = float(v) / max(frames, 1)
    qa = m[target, "qa"]
    for k in QA_FIGURES:
        if k in qa:
            out[f"qa_{k}"] = float(qa[k])
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--session", type=Path, default=None,
                    help="simulated session folder (default: out/bench/annotate/<preset>-session, simulated if missing)")
    ap.add_argument("--sim-preset", default="demo", help="simulator preset of a new session (demo, tiny)")
    ap.add_argument("--sequence", default="index_press_high", help="substring of the annotated sequence's name")
    ap.add_argument("--init", dest="init_mode", default="real", choices=list(INIT_MODES),
                    help="real: the real sync and init stages; groundtruth: the ground-truth stand-ins")
    ap.add_argument("--repeats", type=int, default=1, help="runs into fresh stores (figures: median)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device of the fitting stages")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (one sequence on the machine)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="pipeline config override")
    args = ap.parse_args(argv)
    import torch

    from egopressure.config import load_config
    from egopressure.io.raw import read_raw_session

    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA device available")
    cfg = load_config(overrides=args.overrides)
    session_dir = args.session or ROOT / "out" / "bench" / "annotate" / f"{args.sim_preset}-session"
    session_dir = simulated_session(session_dir, args.sim_preset)
    target, cal = pick_sequences(read_raw_session(session_dir), args.sequence)
    runs = []
    for _ in range(max(1, args.repeats)):
        tmp = Path(tempfile.mkdtemp(prefix="annotate-bench-"))
        try:
            runs.append(summarize(run_once(session_dir, tmp, target, cal, args.init_mode, cfg, args.device),
                                  target, cal, args.init_mode))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    out = {k: float(statistics.median(r[k] for r in runs)) for k in runs[0]}
    variant = "real sync + init" if args.init_mode == "real" else "GROUND-TRUTH STAND-IN sync + init (not the headline)"
    out = {"variant_init": args.init_mode, "device": args.device, "threads": args.threads, "repeats": len(runs),
           "session": session_dir.name, "sequence": target, **out}
    f = out["annotated_frames"]
    print(f"annotation benchmark: {target} ({int(f)} annotated frames), {variant}, {args.device}, "
          f"{args.threads} torch threads, median of {len(runs)}")
    print()
    print(f"{'stage':<8} {'s/frame wall':>13} {'s/frame CPU':>12}")
    for st in ("init", "pose", "shape"):
        if args.init_mode == "groundtruth" and st == "init":
            print(f"{'init':<8} {'(stand-in)':>13} {'':>12}")
            continue
        print(f"{st:<8} {out[f'{st}_s_per_frame_wall']:>13.2f} {out[f'{st}_s_per_frame_cpu']:>12.2f}")
    print(f"{'total':<8} {out['annotation_s_per_frame_wall']:>13.2f} {out['annotation_s_per_frame_cpu']:>12.2f}"
          f"   (target <= 3 s/frame wall on 2 cores)")
    print(f"pose + shape: {out['pose_shape_s_per_frame_wall']:.2f} s/frame wall = "
          f"{out['pose_shape_frames_per_s']:.2f} annotated frames per second (GPU target >= 5)")
    print(f"calibration (per participant and hand, {int(out['calibration_frames'])} frames fitted): "
          f"{out['calibration_s_wall']:.1f} s wall; amortized over this one sequence "
          f"{out['annotation_with_calibration_s_per_frame_wall']:.2f} s/frame")
    if args.init_mode == "real":
        print(f"ingest {out['ingest_s_wall']:.1f} s, sync {out['sync_s_wall']:.1f} s, qa {out['qa_s_wall']:.1f} s "
              f"(wall, this sequence; not in the annotation figure)")
    print()
    print(f"{'hot spot':<44} {'s/frame':>8}")
    for (st, key), label in HOT_SPOTS.items():
        k = f"{st}_{key}_per_frame"
        if k in out:
            print(f"{label:<44} {out[k]:>8.3f}")
    print()
    print(f"{'QA figure':<28} {'init':>8} {'pose':>8} {'shape':>8}")
    for name, unit in (("L_M", ""), ("L_D", ""), ("tips_mm", " (vs ground truth)")):
        vals = [out.get(f"qa_{name}_{s}") for s in ("init", "pose", "shape")]
        print(f"{name + unit:<28} " + " ".join(f"{v:>8.4f}" if v is not None else f"{'-':>8}" for v in vals))
    for k in ("mpjpe_mm_shape", "v2v_mm_shape", "pressure_mae_kpa", "pressure_contact_iou", "pressure_volumetric_iou"):
        if f"qa_{k}" in out:
            print(f"{k:<28} {out[f'qa_{k}']:>26.4f}")
    print(json.dumps(out, sort_keys=True))
    return out


if __name__ == "__main__":
    main()
