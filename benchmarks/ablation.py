"""Loss-term ablation of the annotation (paper, supplementary table "3D tips
error against manual annotations", with L_D and L_M).

    .venv/bin/python benchmarks/ablation.py [--session DIR] [--frames N] [--variants full,no_mask,...]
        [--init real|groundtruth] [--quick] [--set SECTION.KEY=VALUE ...] [--device cpu|cuda]
        [--threads 1] [--keep DIR]

On a simulated session (rig simulator preset `tiny`, `--frames` pulses per
sequence; or `--session`), it runs ingest, sync and init of every sequence
into a fresh store, the β-calibration once, then per variant the pose and
shape stages and the QA stage of every annotated sequence, each variant into
its own store (the variants that only touch the shape stage reuse the full
objective's pose). The stages run as plain functions (benchmarks/_stages.py,
shared with benchmarks/annotate.py) at the pipeline config
(`egopressure/configs/default.yaml` with the `--set` overrides), `--quick`
shortening the fitting schedules on top.

`--init` picks where the fit starts (printed in the table's header and the
init row's label, and the JSON's "variant_init"):

- real (the default): the pipeline's own sync and init stages, so the
  figures are those of the annotation a workspace run gives: init's masks
  (segmenter + GrabCut) and its regressed, triangulated, depth-fitted pose;
- groundtruth: the stand-ins of tests/fit/sim_setup.py (sync from the
  simulator's timeline; init = the TRUE hand masks and the ground-truth pose
  with HaMeR-like noise). It isolates the loss terms from init's errors.
  Every table below (f3e9fa2 and earlier) was measured this way, before
  `--init real` existed.

The variants:

- full: the pipeline config's pose / shape / calibration sections;
- no_mask, no_appearance, no_depth: render weight 0 in pose and shape;
- no_intersection: self-intersection and pad collision weights 0 in pose and shape;
- no_temporal: pose `weight_temporal` 0;
- no_arap, no_normal, no_laplacian, no_offset: shape regularizer weight 0;
- no_pressure: shape `weight_pressure` and `weight_contact` 0.

Per variant it reports the 3D tips error (mm) against tips triangulated from
simulated manual clicks (`egopressure.qa.clicks`: visible nail tips of the
static views, click noise 1.5 px and the 2 px reprojection filter, both
scaled from the rig's 2560-px-wide colour images to the simulated ones so
that they mean what they mean on the real rig), the same error against the
exact ground-truth tips (timeline frames matched to the simulator's pulses
by OS time, as the QA stage does), the MPJPE (mm), and the QA stage's hard
L_D and L_M of the shape-stage mesh (overall row of "Losses by Stages",
unitless). The init row gives the same figures for init (real or stand-in).
Prints a table; the last line is one JSON object (units in the key names;
"variants": name -> figures; "init": the init row; "upstream_s" /
"calibration_s": wall seconds of ingest + sync + init of every sequence and
of the β-calibration).

`--quick`: shorter schedules (pose crops (32, 12), (64, 6); shape (64, 8) at
its default objective, 10 pressure iterations; calibration at the quick pose
schedule, every 2nd frame) so that the 11 variants x 16 frames run in a few
minutes on 2 cores. It does not touch init: `--set init.depth_articulated=false`
etc. shorten that.

On the real init, the whole table has not been measured yet. A smoke run
(3938e38 plus uncommitted simulator / hand-prior work in progress; CPU, 1
torch thread, a loaded machine; the tiny session of seed 0, 8 timeline frames,
13 click-triangulated tips kept; 51 s in all), `--init real --quick --variants
full,no_depth,no_arap --set init.depth_articulated=false --set
init.mask_refine=none --set init.fit_iterations=20`: init tips vs clicks /
vs GT 30.83 / 14.77 mm, MPJPE 8.18 mm, L_D 0.271, L_M 0.189; full 14.79 /
9.33 mm, 5.90 mm, 0.219, 0.130; no_depth 17.25 / 10.18 mm, 6.74 mm, 0.242,
0.150; no_arap as full but L_D 0.215, L_M 0.126. The real init starts
about as far from the truth as the stand-in (14.8 vs 13.1 mm), but the fit
ends twice as far (9.3 vs 4.2 mm for `--init groundtruth --quick` on the
same session and tree), where the stand-in fits the true masks.

Measured at f3e9fa2 with `--init groundtruth` (the only mode then; CPU, 1
torch thread, 2 cores; the tiny preset session, seed 0: calibration routine +
index_press_high, 16 pulses each, 320 x 180 colour; 14 annotated frames, 24
click-triangulated tips kept; 2 min 25 s in all),
`.venv/bin/python benchmarks/ablation.py --init groundtruth --quick --keep out/ablation`:

    variant           tips vs clicks mm  median mm  tips vs GT mm  MPJPE mm     L_D     L_M   s
    init                          14.91                     13.06     11.78  0.3550  0.2538
    full                           3.83       3.54           4.05      2.52  0.1437  0.0556  16
    no_mask                        4.07       3.86           4.95      3.09  0.1526  0.0675  15
    no_appearance                  4.08       3.42           4.14      2.75  0.1497  0.0598  14
    no_depth                       4.47       3.76           3.89      2.54  0.1543  0.0609  15
    no_intersection                3.34       3.12           3.74      2.32  0.1399  0.0524  14
    no_temporal                    5.05       3.76           5.08      3.28  0.1521  0.0647  17
    no_arap                        3.83       3.54           4.05      2.52  0.1415  0.0544   7
    no_normal                      3.83       3.54           4.05      2.52  0.1437  0.0557   8
    no_laplacian                   3.83       3.54           4.05      2.52  0.1406  0.0519   7
    no_offset                      3.83       3.54           4.05      2.52  0.1418  0.0541   7
    no_pressure                    3.83       3.54           4.05      2.52  0.1436  0.0556   7

At 180c040 (the shape stage's L_R at blur 0.5 and lambda_M / lambda_D 1) the
pose columns were the same and full's L_D / L_M 0.1538 / 0.0643: the shape
stage hardly moved the surface. At 5cb631d (L_temp weight 0.001, the shape
stage moving the fingertip keypoints with their displaced vertices) full was
3.64 / 3.80 mm, MPJPE 2.74 mm, L_D 0.156, L_M 0.068; at 0d03a02
(soft-silhouette width 0.1 and the learning rate halved at 64 px) 4.38 /
4.65 mm, MPJPE 3.37 mm, L_D 0.174, L_M 0.084.

What the ground-truth stand-in runs show (and where they disagree with the
paper's table: 5.68 mm full, 7.7-8.6 mm for every ablated term):

- The full objective takes init's 14.9 mm tips error (vs clicks) to 3.8 mm
  (4.1 mm vs the exact tips), L_D 0.355 -> 0.144 and L_M 0.254 -> 0.056:
  the same size of gain as the paper's (its full: 5.68 mm, L_D 0.125,
  L_M 0.049).
- Dropping the mask, the appearance or the temporal term hurts in every
  column: tips vs GT 4.05 -> 4.95 / 4.14 / 5.08 mm, MPJPE 2.52 -> 3.09 /
  2.75 / 3.28 mm, L_M 0.056 -> 0.068 / 0.060 / 0.065. Without the temporal
  term the tips error against the clicks rises most (3.83 -> 5.05 mm), as
  in the paper.
- Dropping the depth term raises the error against the clicks (4.47 mm)
  and both hard losses, but not the error against the exact tips (3.89 mm).
- Dropping the intersection term helps in every column (tips 3.34 / 3.74 mm
  vs clicks / GT, MPJPE 2.32 mm, L_M 0.052). The paper's +2.3 mm is not
  reproduced at this size.
- The shape-stage regularizers trade the fit to the masks and depth for a
  plausible surface: without ARAP, the Laplacian or the offset term L_D and
  L_M fall a little further (L_M 0.054 / 0.052 / 0.054); the normal and the
  pressure / contact terms change them by at most 0.0001. None of them moves
  the keypoints: those are the LBS mesh's (the paper reports 2.6-2.9 mm for
  each, which would need its tips measured on the displaced surface).
- 24 triangulated tips from one 16-frame sequence: differences below ~0.5 mm
  in the clicks column are noise (the appearance term's effect flipped sign
  between 5cb631d and 180c040). More sequences and frames, and the default
  schedules, are needed before reading the small differences.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # _stages (also when imported by the tests)
from _stages import INIT_MODES, Clock, run_upstream  # noqa: E402

TIPS = [4, 8, 12, 16, 20]
RIG_COLOR_WIDTH = 2560
"""Width of the real rig's static colour images: click noise and the 2 px filter are defined there."""

POSE_VARIANTS = ("full", "no_mask", "no_appearance", "no_depth", "no_intersection", "no_temporal")
SHAPE_VARIANTS = ("no_arap", "no_normal", "no_laplacian", "no_offset", "no_pressure")
VARIANTS = POSE_VARIANTS + SHAPE_VARIANTS
INIT_LABELS = {"real": "real sync + init stages",
               "groundtruth": "GROUND-TRUTH STAND-IN sync + init (true masks, noisy true pose; not the headline)"}
"""How the table's header names each `--init` mode."""


def _quick_configs(quick: bool, cfg):
    """(PoseConfig, ShapeConfig, CalibrationConfig): the `PipelineConfig` `cfg`'s, with `quick` schedules."""
    from egopressure.fit.config import RenderObjectiveConfig

    if not quick:
        return cfg.pose, cfg.shape, cfg.calibration
    pose = cfg.pose.model_copy(update={"render": RenderObjectiveConfig(crop_schedule=((32, 12), (64, 6)))})
    shape = cfg.shape.model_copy(update={"render": cfg.shape.render.model_copy(update={"crop_schedule": ((64, 8),)}),
                                         "pressure_iterations": 10})
    return pose, shape, cfg.calibration.model_copy(update={"pose": pose})


def variant_configs(name: str, pose, shape):
    """(PoseConfig, ShapeConfig) of a variant from the base configs."""
    def upd(cfg, **kw):
        return cfg.model_copy(update=kw, deep=True)

    def render_off(cfg, field):
        return upd(cfg, render=upd(cfg.render, **{field: 0.0}))

    if name == "full":
        return pose, shape
    if name in ("no_mask", "no_appearance", "no_depth"):
        field = {"no_mask": "weight_mask", "no_appearance": "weight_appearance", "no_depth": "weight_depth"}[name]
        return render_off(pose, field), render_off(shape, field)
    if name == "no_intersection":
        return upd(pose, weight_intersection=0.0, weight_pad_collision=0.0), upd(shape, weight_intersection=0.0)
    if name == "no_temporal":
        return upd(pose, weight_temporal=0.0), shape
    field = {"no_arap": ("weight_arap",), "no_normal": ("weight_normal",), "no_laplacian": ("weight_laplacian",),
             "no_offset": ("weight_offset",), "no_pressure": ("weight_pressure", "weight_contact")}.get(name)
    if field is None:
        raise SystemExit(f"--variants: unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    return pose, upd(shape, **{f: 0.0 for f in field})


def simulated_session(path: Path, frames: int) -> Path:
    from egopressure.synth import sim_preset, simulate_session

    if (path / "COMPLETE").is_file():
        return path
    # the calibration routine needs its 16 pulses
    return simulate_session(path, sim_preset("tiny", frames_per_sequence=frames, calibration_frames=max(16, frames)))


def _tips_vs_truth(session: Path, seq: str, sync, keypoints: np.ndarray, has: np.ndarray,
                   max_dt_us: int) -> tuple[float, float]:
    """(tips error mm, MPJPE mm) of keypoints (T, 21, 3) on the sync stage's
    timeline vs the ground truth at the pulse nearest in OS time (within
    `max_dt_us`), over the frames `has` that have one."""
    from egopressure.qa.metrics import match_timeline
    from egopressure.synth import load_groundtruth

    gt = load_groundtruth(session, seq)
    with h5py.File(sync.path, "r") as f:
        k = match_timeline(f["timeline/os_timestamp_us"][()], gt.timeline["os_time_us"], max_dt_us)
    has = has & (k >= 0)
    if not has.any():
        raise SystemExit(f"{seq}: no annotated frame of the timeline matches a ground-truth pulse within {max_dt_us} us")
    gk = gt.mesh["keypoints"].astype(np.float64)[k[has]]
    e = np.linalg.norm(keypoints[has] - gk, axis=-1) * 1000.0
    return float(e[:, TIPS].mean()), float(e.mean())


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--session", type=Path, help="a simulated session (default: simulate the tiny preset)")
    ap.add_argument("--frames", type=int, default=16, help="pulses per simulated gesture sequence (>= 12; ignored with --session)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated; 'full' is always run")
    ap.add_argument("--init", dest="init_mode", default="real", choices=list(INIT_MODES),
                    help="real: the real sync and init stages; groundtruth: the ground-truth stand-ins")
    ap.add_argument("--quick", action="store_true", help="shorter optimization schedules")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="pipeline config override")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--keep", type=Path, help="work folder to keep (stores, clicks); default: a temporary one")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated clicks")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: no CUDA device available")
    from egopressure.config import load_config
    from egopressure.io.raw import read_raw_session
    from egopressure.io.store import SequenceStore
    from egopressure.qa.clicks import simulate_clicks
    from egopressure.qa.manual import evaluate_against_clicks, pool_evaluations, read_init_keypoints
    from egopressure.qa.tip_triangulation import MAX_REPROJECTION_PX
    from egopressure.stages.calibration import run_calibration
    from egopressure.stages.pose import run_pose
    from egopressure.stages.qa import groundtruth_for, run_qa
    from egopressure.stages.shape import run_shape

    cfg = load_config(overrides=args.overrides)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    variants = ["full"] + [v for v in variants if v != "full"]
    for v in variants:
        variant_configs(v, cfg.pose, cfg.shape)  # validates the names
    work = args.keep or Path(tempfile.mkdtemp(prefix="ablation-"))
    work.mkdir(parents=True, exist_ok=True)
    session = args.session or simulated_session(work / "session", args.frames)
    pose_cfg, shape_cfg, cal_cfg = _quick_configs(args.quick, cfg)
    clock = Clock()
    seqs = clock.run("upstream", lambda: run_upstream(session, work / "store", None, args.init_mode, cfg, clock))
    cals = [s for s in seqs.values() if s.is_calibration]
    if not cals:
        raise SystemExit(f"{session}: no calibration sequence (sequence.json is_calibration) to fit β on")
    cal, ann = cals[0], [s for s in seqs.values() if not s.is_calibration]
    rc = clock.run("calibration", lambda: run_calibration(cal.store, cal.ingest, cal.sync, cal.init, cal_cfg,
                                                          device=args.device))
    print(f"init: {INIT_LABELS[args.init_mode]}; ingest + sync + init {clock.wall['upstream']:.0f} s, "
          f"calibration {clock.wall['calibration']:.0f} s, {len(ann)} annotated sequence(s)", flush=True)

    width = read_raw_session(session).calibration["1"].color.width
    scale = width / RIG_COLOR_WIDTH
    noise_px, max_px = 1.5 * scale, MAX_REPROJECTION_PX * scale
    clicks = {s.name: simulate_clicks(session, s.name, noise_px=noise_px, seed=args.seed, sync=s.sync) for s in ann}
    max_dt = cfg.qa.groundtruth_max_dt_us

    rows: dict[str, dict] = {}
    pose_refs: dict[str, dict] = {}
    for v in variants:
        pc, sc = variant_configs(v, pose_cfg, shape_cfg)
        w0 = time.perf_counter()
        evals, tips_gt, mpjpe, lm, ld, lm0, ld0 = [], [], [], [], [], [], []
        for s in ann:
            store = SequenceStore(work / "variants" / v, s.name)
            if v in POSE_VARIANTS:
                pose = run_pose(store, s.ingest, s.sync, s.init, rc.ref, pc, device=args.device).ref
                pose_refs.setdefault(v, {})[s.name] = pose
            else:
                pose = pose_refs["full"][s.name]
            shape = run_shape(store, s.ingest, s.sync, s.init, pose, sc, device=args.device).ref
            qa = run_qa(store, s.ingest, s.sync, s.init, pose, shape, cfg.qa,
                        groundtruth=groundtruth_for(session_dir=session, sequence=s.name), device=args.device)
            table = qa.summary["table"]
            lm.append(table["L_M"]["overall"]["shape"])
            ld.append(table["L_D"]["overall"]["shape"])
            lm0.append(table["L_M"]["overall"]["init"])
            ld0.append(table["L_D"]["overall"]["init"])
            with h5py.File(shape.path, "r") as f:
                kp, has = f["joint_position"][()].astype(np.float64), f["has_annotation"][()].astype(bool)
            tg, mp = _tips_vs_truth(session, s.name, s.sync, kp, has, max_dt)
            tips_gt.append(tg)
            mpjpe.append(mp)
            evals.append(evaluate_against_clicks({"ingest": s.ingest, "sync": s.sync, "init": s.init, "shape": shape},
                                                 clicks[s.name], max_reprojection_px=max_px))
        pooled = pool_evaluations(evals)
        rows[v] = {"tips_vs_clicks_mm": pooled["annotation"]["mean_mm"],
                   "tips_vs_clicks_median_mm": pooled["annotation"]["median_mm"],
                   "tips_vs_gt_mm": float(np.mean(tips_gt)), "mpjpe_mm": float(np.mean(mpjpe)),
                   "L_D": float(np.mean(ld)), "L_M": float(np.mean(lm)), "seconds": time.perf_counter() - w0,
                   "tips_kept": pooled["tips_kept"], "init_tips_vs_clicks_mm": pooled["init"]["mean_mm"],
                   "init_L_D": float(np.mean(ld0)), "init_L_M": float(np.mean(lm0))}
        r = rows[v]
        print(f"  {v:<16} tips {r['tips_vs_clicks_mm']:.2f} mm (vs GT {r['tips_vs_gt_mm']:.2f})  "
              f"L_D {r['L_D']:.4f}  L_M {r['L_M']:.4f}  {r['seconds']:.0f} s", flush=True)

    # init row: init (real or stand-in) against the same clicks and truth
    init_tips_gt, init_mpjpe = [], []
    for s in ann:
        ik = read_init_keypoints(s.init.path, cfg.init.assets.hand_model)
        tg, mp = _tips_vs_truth(session, s.name, s.sync, ik, np.isfinite(ik).all((1, 2)), max_dt)
        init_tips_gt.append(tg)
        init_mpjpe.append(mp)
    full = rows["full"]
    init_label = "init (real)" if args.init_mode == "real" else "init (stand-in)"
    print()
    print(f"ablation, init = {INIT_LABELS[args.init_mode]}; {args.device}, {args.threads} torch thread(s)"
          f"{', quick schedules' if args.quick else ''}")
    print(f"simulated clicks: noise {noise_px:.3f} px, filter {max_px:.3f} px ({width}-px-wide images = "
          f"1.5 / 2 px at {RIG_COLOR_WIDTH} px); tips kept: {full['tips_kept']}")
    head = ["variant", "tips vs clicks mm", "median mm", "tips vs GT mm", "MPJPE mm", "L_D", "L_M", "s"]
    print("  ".join(f"{h:>17}" if i else f"{h:<16}" for i, h in enumerate(head)))
    print(f"{init_label:<16}  {full['init_tips_vs_clicks_mm']:>17.2f}  {'':>17}  {np.mean(init_tips_gt):>17.2f}  "
          f"{np.mean(init_mpjpe):>17.2f}  {full['init_L_D']:>17.4f}  {full['init_L_M']:>17.4f}  {'':>17}")
    for v, r in rows.items():
        print(f"{v:<16}  {r['tips_vs_clicks_mm']:>17.2f}  {r['tips_vs_clicks_median_mm']:>17.2f}  "
              f"{r['tips_vs_gt_mm']:>17.2f}  {r['mpjpe_mm']:>17.2f}  {r['L_D']:>17.4f}  {r['L_M']:>17.4f}  "
              f"{r['seconds']:>17.0f}")
    out = {"variant_init": args.init_mode, "frames_per_sequence": args.frames if args.session is None else None,
           "quick": bool(args.quick), "overrides": list(args.overrides), "device": args.device,
           "click_noise_px": noise_px, "reprojection_filter_px": max_px,
           "upstream_s": clock.wall["upstream"], "calibration_s": clock.wall["calibration"],
           "tips_kept": full["tips_kept"],
           "init": {"tips_vs_clicks_mm": full["init_tips_vs_clicks_mm"], "tips_vs_gt_mm": float(np.mean(init_tips_gt)),
                    "mpjpe_mm": float(np.mean(init_mpjpe)), "L_D": full["init_L_D"], "L_M": full["init_L_M"]},
           "variants": {v: {k: r[k] for k in ("tips_vs_clicks_mm", "tips_vs_clicks_median_mm", "tips_vs_gt_mm",
                                              "mpjpe_mm", "L_D", "L_M")} | {"wall_s": r["seconds"]}
                        for v, r in rows.items()}}
    print(json.dumps(out, sort_keys=True))
    return out


if __name__ == "__main__":
    main()
