"""The paper's pose fine-tuning table: the HaMeR-style regressor before and
after fine-tuning on the annotated dataset, MPJPE and Procrustes-aligned
reconstruction error (PA-MPJPE) of the 21 joints in mm, on the held-out
participants.

    .venv/bin/python benchmarks/pose_finetune.py                      # default CPU scale
    .venv/bin/python benchmarks/pose_finetune.py --finetune-steps 1500 --pose-views 6000 --pose-steps 1500
    .venv/bin/python benchmarks/pose_finetune.py --baseline shipped --shipped-weights .cache/init-views/init_net-seed0.pt

The regressor is the init's `InitNet` (its PyTorch side; `pose_regressor.onnx`
is its HaMeR-interface export). "Fine-tuned" = a baseline net trained further
on crops of the annotated dataset's training participants (every camera),
`--finetune-steps` x the batch (16), with the init build's crops,
augmentation and losses. The baseline ("before") is one of (`--baseline`):

- `matched` (default): a compute-matched baseline. InitNet is pretrained on
  the init's generic simulated views (random cameras, hands and poses: the
  analogue of HaMeR's training data, not this dataset; `--pose-views`,
  `--pose-steps`, cached under --work), then trained for the same
  `--finetune-steps` x batch with the same optimizer and schedule as the
  fine-tuning, on those generic views. Baseline and fine-tuned net start from
  the same pretrained weights and have the same training budget: only the
  data of the last phase differs, so the gain is that of the annotated data,
  not of more training steps.
- `shipped`: the shipped `models/pose_regressor.onnx` (built by
  `egopressure.init.training.build`; views, steps and batch from its
  manifest) is the baseline row; the fine-tuning starts from its PyTorch
  weights, which the repository does not ship: `build_models` keeps them in
  its cache (`egopressure models build --cache DIR` writes
  DIR/init_net-seed<seed>.pt), passed as `--shipped-weights` and checked
  against the ONNX file before use.

The data is any annotated workspace given as --workspace (the pipeline's own
annotation, as `flows.build_dataset` writes it, or a ground-truth one);
without it, the simulated dataset of `benchmarks/pressure_tables.py` (same
--work cache) annotated with the simulator's ground truth. MPJPE is
wrist-aligned; PA-MPJPE after a similarity (Procrustes) alignment. The table
and the last line, one JSON object, name the baseline (`"baseline"`; the
`*_pretrained_*` figures are the baseline row's).

Measured 2026-12-24, a smoke-scale run of the default (matched) baseline
(CPU, 1 thread, the 2-core machine shared with other test runs; 2
participants x 2 hands x 1 gesture x 24 frames, simulator ground truth as the
annotation; 253 s in all, 99 s for the baseline, 51 s of fine-tuning). At this
scale (40 pretraining steps on 96 views) the absolute errors are those of a
barely trained net; it checks the benchmark end to end, not the paper's
figures:

    .venv/bin/python benchmarks/pose_finetune.py --work /tmp/lt/bench --participants 2 \
        --gestures index_press_high --frames 24 --pose-views 96 --pose-steps 40 --finetune-steps 40 --threads 1

    baseline = matched: pretrained 40 steps x 16 on 96 generic simulated views, then 40 steps x 16 more
               on them (the fine-tuning's budget)
    fine-tuned = the baseline's start + 40 steps x 16 on 237 annotated views
    held-out p_002                      views  MPJPE [mm]  Reconstruction Error [mm]
    Fine-tuned regressor (all)            237       68.27                       8.08
    Baseline (matched) (all)              237       92.52                      24.77
    Fine-tuned regressor (ego)             30      112.64                       8.99
    Baseline (matched) (ego)               30      143.52                      24.14
    Fine-tuned regressor (exo)            207       61.83                       7.95
    Baseline (matched) (exo)              207       85.12                      24.86

With the same training budget, the annotated data cuts MPJPE 1.4x and
PA-MPJPE 3.1x here. A run at the default scale (or with --baseline shipped)
has not been measured since the change.

Measured 2026-12-14, before the compute-matched baseline existed (CPU, 1
thread, the 2-core machine shared with another benchmark; 6 participants x 2
hands x 2 gestures x 24 frames, simulator ground truth as the annotation).
Its "pretrained" row had 300 pretraining steps on 400 views and no share of
the fine-tuning's 300 steps, a weaker baseline than the shipped regressor
(2148 views, 900 steps x 12) and than the fine-tuned net's own budget:

    .venv/bin/python benchmarks/pose_finetune.py --participants 6 --frames 24 \
        --pose-views 400 --pose-steps 300 --finetune-steps 300

    held-out p_005, p_006         views  MPJPE mm  PA-MPJPE mm
    pretrained (all cameras)        893     49.04        14.85
    fine-tuned (all cameras)        893     15.50         4.29
    pretrained (ego)                112     24.99         9.62
    fine-tuned (ego)                112     11.90         6.09
    pretrained (exo)                781     52.48        15.60
    fine-tuned (exo)                781     16.01         4.03
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BASELINES = ("matched", "shipped")
"""`--baseline` choices (see the module docstring); the first is the default."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "egopressure-pressure-tables"))
    ap.add_argument("--workspace", default=None, help="any annotated workspace (default: the simulated dataset)")
    ap.add_argument("--participants", type=int, default=6, help="as benchmarks/pressure_tables.py (same cache)")
    ap.add_argument("--gestures", default="index_press_high,press_palm_low")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline", choices=BASELINES, default=BASELINES[0],
                    help="matched: pretrained + the fine-tuning's steps x batch on generic views (default); "
                         "shipped: models/pose_regressor.onnx, fine-tuned from --shipped-weights")
    ap.add_argument("--shipped-weights", default=None,
                    help="--baseline shipped: the shipped build's InitNet state_dict "
                         "(<egopressure models build --cache>/init_net-seed0.pt)")
    ap.add_argument("--pose-views", type=int, default=1200, help="--baseline matched: generic pretraining views")
    ap.add_argument("--pose-steps", type=int, default=600, help="--baseline matched: pretraining steps")
    ap.add_argument("--finetune-steps", type=int, default=300)
    ap.add_argument("--finetune-lr", type=float, default=5e-4)
    ap.add_argument("--frame-stride", type=int, default=1, help="use every n-th frame for fine-tuning views")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    if args.baseline == "shipped" and not args.shipped_weights:
        ap.error("--baseline shipped needs --shipped-weights: the repository ships only the ONNX export of the "
                 "regressor, and fine-tuning needs its PyTorch weights (`egopressure models build --cache DIR` "
                 "keeps them as DIR/init_net-seed0.pt)")
    if args.finetune_steps < 1:
        ap.error("--finetune-steps must be >= 1")
    import torch

    torch.set_num_threads(args.threads)
    from egopressure.synth.gt_store import benchmark_workspace
    from egopressure.learn.datasets import annotated_sequences, participant_split
    from egopressure.learn.pose import InitNetPosePredictor, OnnxPosePredictor, RegressorSettings, \
        annotated_pose_views, evaluate_pose_predictor, finetune_pose_regressor, generic_pose_views, \
        load_regressor, load_shipped_regressor, pretrain_pose_regressor
    from egopressure.progress import Progress

    class Log(Progress):
        def message(self, text: str) -> None:
            print(f"  [{time.strftime('%H:%M:%S')}] {text}", flush=True)

    log = Log()
    t_all = time.perf_counter()
    work = Path(args.work)
    ws = benchmark_workspace(work, args.workspace, args.participants, tuple(args.gestures.split(",")), args.frames,
                             args.seed, log)
    seqs = annotated_sequences(ws)
    if not seqs:
        raise SystemExit(f"{ws.root}: no annotated sequences (no `shape` stage in its store)")
    import h5py

    participants = set()
    for s in seqs:
        with h5py.File(s.ingest.path, "r") as f:
            participants.add(json.loads(f.attrs["sequence_json"])["participant"]["id"])
    split = participant_split(participants)
    train_p = set(split.train) | set(split.val)
    train_views = annotated_pose_views(seqs, participants=train_p, frame_stride=args.frame_stride)
    test_views = annotated_pose_views(seqs, participants=set(split.test))
    if not train_views or not test_views:
        raise SystemExit(f"{ws.root}: {len(train_views)} fine-tuning and {len(test_views)} test views "
                         f"(participants {sorted(participants)}): need both")
    print(f"data: {len(seqs)} sequences; fine-tune on {sorted(train_p)} ({len(train_views)} views), "
          f"test on {list(split.test)} ({len(test_views)} views)", flush=True)
    rs = RegressorSettings(pretrain_views=args.pose_views, pretrain_steps=args.pose_steps, seed=args.seed,
                           finetune_steps=args.finetune_steps, finetune_lr=args.finetune_lr, threads=args.threads)
    budget = f"{args.finetune_steps} steps x {rs.batch}"
    t0 = time.perf_counter()
    if args.baseline == "matched":
        path = pretrain_pose_regressor(work / "pose", rs, log)
        start = load_regressor(path)
        info = torch.load(path, map_location="cpu", weights_only=True)["info"]
        generic = generic_pose_views(work / "pose", rs, log)
        log.message(f"baseline: {budget} more on the {len(generic)} generic views")
        baseline = InitNetPosePredictor(finetune_pose_regressor(start, generic, rs, log), rs.crop_scale, "baseline")
        baseline_info = (f"matched: pretrained {info['steps']} steps x {rs.batch} on {info['views']} generic simulated "
                         f"views, then {budget} more on them (the fine-tuning's budget)")
    else:
        from egopressure.init.training.build import BUILTIN_MODEL_DIR

        manifest = json.loads((BUILTIN_MODEL_DIR / "manifest.json").read_text(encoding="utf-8"))
        start = load_shipped_regressor(args.shipped_weights, BUILTIN_MODEL_DIR, views=test_views[:4])
        baseline = OnnxPosePredictor(BUILTIN_MODEL_DIR / "pose_regressor.onnx", rs.crop_scale, args.threads)
        tr = manifest["training"]
        baseline_info = (f"shipped: models/pose_regressor.onnx, {tr['steps']} steps x {tr['batch']} on "
                         f"{manifest['training_data']['n_views']} generic simulated views")
    t_pre = time.perf_counter() - t0
    t0 = time.perf_counter()
    tuned = InitNetPosePredictor(finetune_pose_regressor(start, train_views, rs, log), rs.crop_scale, "finetuned")
    t_ft = time.perf_counter() - t0
    # per camera group: the head-mounted camera has its own image size in the simulator
    from egopressure.io.frames import SequenceFrames

    with SequenceFrames(seqs[0].ingest, seqs[0].sync, seqs[0].tracking) as fr:
        ego_w = fr.calibration["d"].color.width
    groups = {"all": test_views, "ego": [v for v in test_views if v.image.shape[1] == ego_w],
              "exo": [v for v in test_views if v.image.shape[1] != ego_w]}
    rows = {}
    for name, views in groups.items():
        if views:
            rows[name] = {"pretrained": evaluate_pose_predictor(baseline, views),
                          "finetuned": evaluate_pose_predictor(tuned, views)}
    print()
    print(f"Table: Fine-tuning results of the HaMeR-style regressor (held-out participants {list(split.test)}; mm)")
    print(f"baseline = {baseline_info}")
    print(f"fine-tuned = the baseline's start + {budget} on {len(train_views)} annotated views")
    print(f"{'':<34} {'views':>6} {'MPJPE [mm]':>11} {'Reconstruction Error [mm]':>26}")
    for name, r in rows.items():
        for label, key in (("Fine-tuned regressor", "finetuned"), (f"Baseline ({args.baseline})", "pretrained")):
            e = r[key]
            print(f"{label + ' (' + name + ')':<34} {int(e['samples']):>6} {e['mpjpe_mm']:>11.2f} "
                  f"{e['pa_mpjpe_mm']:>26.2f}")
    figures: dict = {"baseline": args.baseline, "baseline_detail": baseline_info}
    for name, r in rows.items():
        for key in ("pretrained", "finetuned"):
            figures[f"{name}_{key}_mpjpe_mm"] = round(r[key]["mpjpe_mm"], 3)
            figures[f"{name}_{key}_pa_mpjpe_mm"] = round(r[key]["pa_mpjpe_mm"], 3)
        figures[f"{name}_test_views"] = int(r["finetuned"]["samples"])
    figures.update({"train_views": len(train_views), "baseline_s": round(t_pre, 1), "finetune_s": round(t_ft, 1),
                    "finetune_steps": args.finetune_steps, "batch": rs.batch,
                    "total_s": round(time.perf_counter() - t_all, 1)})
    print()
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
