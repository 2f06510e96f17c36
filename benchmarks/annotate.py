"""Annotation benchmark: β-calibration and pose optimization on a simulated session.

    .venv/bin/python benchmarks/annotate.py [--session DIR] [--preset tiny] [--repeats N]
                                            [--device cpu|cuda] [--threads 1]

Simulates (or reuses, `--session`) a session of the rig simulator (preset
`tiny` by default: the calibration routine and index_press_high, 16 frames
each, 320 x 180 colour), writes the ingest stage and the sync / init stand-ins
of tests/fit/sim_setup.py (init = ground truth with HaMeR-like noise), then
runs, `--repeats` times into fresh stores, the calibration stage and the pose
stage (with the calibrated betas) at their default configs, and reports

- time: seconds per fitted frame (wall and process CPU), median over the repeats;
- accuracy vs the simulator's ground truth, for init, the calibration stage (its
  fitted frames, poses written with the calibrated betas) and the pose stage
  (its annotated frames), each against init on the same frames: MPJPE over
  the 21 keypoints, fingertip error, V2V (mean vertex error), mm;
- the shape: L2 error of the betas and V2V of the shape in the canonical
  (flat) pose, mm, for init's median betas and the calibrated betas.

Also the shape stage after each pose stage (`run_shape`, default config):
its seconds per frame and accuracy, and the issue's figure, seconds per
annotated frame for pose + shape, with the share the stages' own timers put
on rendering (the rasterizer and the virtual pressure render).

Prints a table; the last line is one JSON object (units in the key names).

Measured (tiny preset, seed 0, CPU, 1 torch thread, 3 repeats, on a 2-core
machine shared with other jobs, load average ~4, so wall times are inflated
and CPU times are the better guide),
`.venv/bin/python benchmarks/annotate.py --session out/smoke/session --repeats 3`:

    stage        frames  s/frame wall  s/frame CPU  MPJPE mm  tips mm  V2V mm  init MPJPE mm  init tips mm  init V2V mm
    calibration       8          2.35         1.85      1.95     2.56    1.92          16.49         21.08        14.91
    pose             14          1.91         1.45      2.83     4.34    2.56          12.00         13.37        11.39

    shape         beta L2 error  canonical V2V mm
    init median            2.07              7.86
    calibrated             1.34              1.97

Measured at f3e9fa2 (the shape stage's 10 iterations at lambda_M 20 /
lambda_D 6) against e6561a1 (14 iterations), each twice, alternating, on
the same session, `--repeats 3`, machine otherwise idle (the old code run
from a worktree: `PYTHONPATH=<worktree> .venv/bin/python benchmarks/annotate.py`):

    commit    pose s/frame   shape s/frame   pose + shape s/frame   rendering
    f3e9fa2   1.12, 1.41     0.53, 0.60      1.65, 1.98             51%, 51%
    e6561a1   1.14, 1.14     0.75, 0.71      1.89, 1.86             53%, 53%

The shape stage takes 0.77x the time (medians 0.565 vs 0.73 s); the pose
stage is unchanged code, so its 1.12 vs 1.41 is the machine's noise.
Accuracy is the same for both (calibration MPJPE 1.26 mm, pose 1.62 mm,
tips 2.54 mm, V2V 1.47 mm; calibrated canonical V2V 1.07 mm).

Measured 2026-12-15 (same command, 1 repeat, while `make test` ran on the
other core: wall inflated, CPU the guide), after this session's pose-stage
changes (start ranking by the full objective, median batch correction,
diverged frames reverted):

    stage        frames  s/frame wall  s/frame CPU  MPJPE mm  tips mm  V2V mm
    calibration       8          2.37         2.29      1.73     2.39    1.71
    pose             14          3.33         1.78      3.27     4.96    2.81
    shape            14          1.68         1.13      3.28     5.01    2.81
    pose + shape: 5.01 s wall / 2.91 s CPU per annotated frame, 54% rendering

Calibrated shape: beta L2 error 1.49, canonical V2V 1.18 mm (above: 1.34,
1.97). Pose is 0.44 mm MPJPE worse than in the table above, already in the
first batch, where no start ranking or correction acts; with the median
replaced by the mean, or without the init-as-is start, it is within 0.05
mm of this. The table above predates several sessions' changes and I did
not bisect it. On the demo's ONNX-initialized palm press these changes,
with init's new self-intersection term, took pose from 12.1 to 2.6 mm.

Measured at 0d03a02 (same command, 1 repeat, machine otherwise idle), with
the pose stage's backward pass for the first batch and the calibration
fitting the frames t % 2 == 0 (7 of them here):

    stage        frames  s/frame wall  s/frame CPU  MPJPE mm  tips mm  V2V mm
    calibration       7          1.81         1.82      1.72     2.40    1.73
    pose             14          1.63         1.63      3.07     4.64    2.65
    shape            14          0.99         0.99      3.08     4.68    2.66
    pose + shape: 2.61 s wall / 2.63 s CPU per annotated frame, 53% rendering

Calibrated shape: beta L2 error 1.49, canonical V2V 1.17 mm.

Before the fixes that came with this benchmark, the same session gave
calibration 16.5 -> 51.8 mm MPJPE (diverging) and pose 12.0 -> 9.6 mm at
2.6 s/frame wall. `--device cuda` has not been measured (no GPU was lent).
Betas 3-5 and 7-9 of the synthetic hand move its vertices by < 0.4 mm per
unit, so the beta L2 error is dominated by betas the images hardly
constrain; the canonical V2V is the shape error that matters.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "fit"))

TIPS = [4, 8, 12, 16, 20]


def simulated_session(path: Path, preset: str) -> Path:
    from egopressure.synth import sim_preset, simulate_session

    if (path / "COMPLETE").is_file():
        return path
    return simulate_session(path, sim_preset(preset))


def _hand(layer, betas, full_pose, transl):
    import torch

    T = len(full_pose)
    b = np.array(np.broadcast_to(np.asarray(betas, np.float64), (T, 10)))
    t = lambda a: torch.as_tensor(np.array(a, dtype=np.float64))  # noqa: E731
    with torch.no_grad():
        out = layer(t(b), full_pose=t(full_pose), transl=t(transl))
    return out.keypoints.numpy(), out.vertices.numpy()


def _errors(J, V, Jg, Vg) -> dict[str, float]:
    e = np.linalg.norm(J - Jg, axis=-1)
    return {"mpjpe_mm": float(e.mean() * 1000), "tips_mm": float(e[:, TIPS].mean() * 1000),
            "v2v_mm": float(np.linalg.norm(V - Vg, axis=-1).mean() * 1000)}


def run_once(session: Path, store_root: Path, device: str) -> dict:
    """Fresh stores -> calibration + pose; timings and the output refs."""
    from sim_setup import prepare_session

    from egopressure.fit.config import CalibrationConfig, PoseConfig, ShapeConfig
    from egopressure.stages.calibration import run_calibration
    from egopressure.stages.pose import run_pose
    from egopressure.stages.shape import run_shape

    seqs = prepare_session(session, store_root)
    cal = next(s for s in seqs.values() if s.is_calibration)
    ges = [s for s in seqs.values() if not s.is_calibration and s.name.split("_")[1] == cal.name.split("_")[1]]
    out = {"cal_seq": cal, "pose_seqs": ges}
    c0, w0 = time.process_time(), time.perf_counter()
    rc = run_calibration(cal.store, cal.ingest, cal.sync, cal.init, CalibrationConfig(), device=device)
    out["cal_wall"], out["cal_cpu"] = time.perf_counter() - w0, time.process_time() - c0
    out["cal_ref"], out["cal_frames"] = rc.ref, int(rc.metrics["frames_fitted"])
    for st in ("pose", "shape"):
        out[f"{st}_refs"], out[f"{st}_wall"], out[f"{st}_cpu"], out[f"{st}_frames"] = [], 0.0, 0.0, 0
    out["render_s"] = 0.0

    def timed(st, run):
        c0, w0 = time.process_time(), time.perf_counter()
        r = run()
        out[f"{st}_wall"] += time.perf_counter() - w0
        out[f"{st}_cpu"] += time.process_time() - c0
        out[f"{st}_refs"].append(r.ref)
        out[f"{st}_frames"] += int(r.metrics["frames_annotated"])
        # the stage's own timers: rasterization (+ the shape stage's virtual pressure render)
        out["render_s"] += r.metrics["render_share"] * r.metrics["seconds"]
        return r

    for s in ges:
        rp = timed("pose", lambda: run_pose(s.store, s.ingest, s.sync, s.init, rc.ref, PoseConfig(), device=device))
        timed("shape", lambda: run_shape(s.store, s.ingest, s.sync, s.init, rp.ref, ShapeConfig(), device=device))
    return out


def accuracy(session: Path, run: dict) -> dict:
    from egopressure.hand import HandLayer
    from egopressure.hand.synthetic import synthetic_hand
    from egopressure.synth import load_groundtruth

    res: dict[str, float] = {}
    cal = run["cal_seq"]
    gt = load_groundtruth(session, cal.name)
    layer = HandLayer(synthetic_hand(gt.attrs["hand_side"]))
    bg = np.asarray(gt.mano["betas"], np.float64)
    Jg, Vg = _hand(layer, bg, gt.mano["full_pose"], gt.mano["transl"])
    with h5py.File(cal.init.path, "r") as f:
        ib, ifp, itr = f["betas"][()], f["full_pose"][()], f["transl"][()]
    Ji, Vi = _hand(layer, ib, ifp, itr)
    with h5py.File(run["cal_ref"].path, "r") as f:
        cb, cfp, ctr, fr = f["betas"][()].astype(np.float64), f["full_pose"][()], f["transl"][()], f["frames"][()]
    J, V = _hand(layer, cb, cfp[fr], ctr[fr])
    res.update({f"calibration_{k}": v for k, v in _errors(J, V, Jg[fr], Vg[fr]).items()})
    res.update({f"calibration_init_{k}": v for k, v in _errors(Ji[fr], Vi[fr], Jg[fr], Vg[fr]).items()})
    zeros = np.zeros((1, 48)), np.zeros((1, 3))
    v_gt = _hand(layer, bg, *zeros)[1][0]
    med = np.median(ib, axis=0)
    res["betas_init_l2_error"] = float(np.linalg.norm(med - bg))
    res["betas_calibrated_l2_error"] = float(np.linalg.norm(cb - bg))
    res["shape_init_canonical_v2v_mm"] = float(np.linalg.norm(_hand(layer, med, *zeros)[1][0] - v_gt, axis=-1).mean() * 1000)
    res["shape_calibrated_canonical_v2v_mm"] = float(
        np.linalg.norm(_hand(layer, cb, *zeros)[1][0] - v_gt, axis=-1).mean() * 1000)
    Js, Vs, Jis, Vis, Jgs, Vgs, Jss, Vss = [], [], [], [], [], [], [], []
    for s, ref, sref in zip(run["pose_seqs"], run["pose_refs"], run["shape_refs"]):
        gt = load_groundtruth(session, s.name)
        Jg, Vg = _hand(layer, np.asarray(gt.mano["betas"], np.float64), gt.mano["full_pose"], gt.mano["transl"])
        with h5py.File(s.init.path, "r") as f:
            Ji, Vi = _hand(layer, f["betas"][()], f["full_pose"][()], f["transl"][()])
        with h5py.File(ref.path, "r") as f:
            ann, J, V = f["has_annotation"][()], f["joints"][()], f["vertices"][()]
        with h5py.File(sref.path, "r") as f:
            ann = ann & f["has_annotation"][()].astype(bool)
            Jsh, Vsh = f["joint_position"][()], f["vertices"][()]
        for acc, x in ((Js, J), (Vs, V), (Jis, Ji), (Vis, Vi), (Jgs, Jg), (Vgs, Vg), (Jss, Jsh), (Vss, Vsh)):
            acc.append(x[ann])
    cat = np.concatenate
    res.update({f"pose_{k}": v for k, v in _errors(cat(Js), cat(Vs), cat(Jgs), cat(Vgs)).items()})
    res.update({f"shape_{k}": v for k, v in _errors(cat(Jss), cat(Vss), cat(Jgs), cat(Vgs)).items()})
    res.update({f"pose_init_{k}": v for k, v in _errors(cat(Jis), cat(Vis), cat(Jgs), cat(Vgs)).items()})
    res.update({f"shape_init_{k}": res[f"pose_init_{k}"] for k in ("mpjpe_mm", "tips_mm", "v2v_mm")})
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--session", type=Path, default=ROOT / "out" / "bench" / "annotate" / "session",
                    help="simulated session folder (simulated there if missing)")
    ap.add_argument("--preset", default="tiny", help="simulator preset for a new session")
    ap.add_argument("--repeats", type=int, default=1, help="runs into fresh stores (timings: median)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device of the fitting")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA device available")
    session = simulated_session(args.session, args.preset)
    runs = []
    for _ in range(max(1, args.repeats)):
        tmp = Path(tempfile.mkdtemp(prefix="annotate-bench-"))
        try:
            r = run_once(session, tmp, args.device)
            acc = accuracy(session, r)  # reads the stores: before they are removed
            runs.append((r, acc))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    med = lambda xs: float(statistics.median(xs))  # noqa: E731
    r0, acc = runs[0]  # accuracy is deterministic on CPU; the first run's
    out = {
        "device": args.device, "threads": args.threads, "repeats": len(runs), "preset": args.preset,
        "calibration_frames": r0["cal_frames"], "pose_frames": r0["pose_frames"],
        "calibration_s_per_frame_wall": med([r["cal_wall"] / max(r["cal_frames"], 1) for r, _ in runs]),
        "calibration_s_per_frame_cpu": med([r["cal_cpu"] / max(r["cal_frames"], 1) for r, _ in runs]),
        "pose_s_per_frame_wall": med([r["pose_wall"] / max(r["pose_frames"], 1) for r, _ in runs]),
        "pose_s_per_frame_cpu": med([r["pose_cpu"] / max(r["pose_frames"], 1) for r, _ in runs]),
        "shape_frames": r0["shape_frames"],
        "shape_s_per_frame_wall": med([r["shape_wall"] / max(r["shape_frames"], 1) for r, _ in runs]),
        "shape_s_per_frame_cpu": med([r["shape_cpu"] / max(r["shape_frames"], 1) for r, _ in runs]),
        # the figure: one annotated frame = its pose optimization + its shape refinement
        "pose_shape_s_per_frame_wall": med([r["pose_wall"] / max(r["pose_frames"], 1)
                                            + r["shape_wall"] / max(r["shape_frames"], 1) for r, _ in runs]),
        "pose_shape_s_per_frame_cpu": med([r["pose_cpu"] / max(r["pose_frames"], 1)
                                           + r["shape_cpu"] / max(r["shape_frames"], 1) for r, _ in runs]),
        "pose_shape_render_share": med([r["render_s"] / max(r["pose_wall"] + r["shape_wall"], 1e-9) for r, _ in runs]),
        **acc,
    }
    print(f"{'stage':<12} {'frames':>6} {'s/frame wall':>13} {'s/frame CPU':>12} {'MPJPE mm':>9} {'tips mm':>8} "
          f"{'V2V mm':>7} {'init MPJPE mm':>14} {'init tips mm':>13} {'init V2V mm':>12}")
    for st, n in (("calibration", out["calibration_frames"]), ("pose", out["pose_frames"]),
                  ("shape", out["shape_frames"])):
        print(f"{st:<12} {n:>6} {out[f'{st}_s_per_frame_wall']:>13.2f} {out[f'{st}_s_per_frame_cpu']:>12.2f} "
              f"{out[f'{st}_mpjpe_mm']:>9.2f} {out[f'{st}_tips_mm']:>8.2f} {out[f'{st}_v2v_mm']:>7.2f} "
              f"{out[f'{st}_init_mpjpe_mm']:>14.2f} {out[f'{st}_init_tips_mm']:>13.2f} {out[f'{st}_init_v2v_mm']:>12.2f}")
    print(f"pose + shape: {out['pose_shape_s_per_frame_wall']:.2f} s wall / {out['pose_shape_s_per_frame_cpu']:.2f} s CPU "
          f"per annotated frame (target <= 3 on 2 CPU cores), {100 * out['pose_shape_render_share']:.0f}% of it rendering")
    print()
    print(f"{'shape':<12} {'beta L2 error':>14} {'canonical V2V mm':>17}")
    print(f"{'init median':<12} {out['betas_init_l2_error']:>14.2f} {out['shape_init_canonical_v2v_mm']:>17.2f}")
    print(f"{'calibrated':<12} {out['betas_calibrated_l2_error']:>14.2f} {out['shape_calibrated_canonical_v2v_mm']:>17.2f}")
    print(json.dumps(out, sort_keys=True))
    return out


if __name__ == "__main__":
    main()
