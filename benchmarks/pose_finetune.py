"""The paper's pose fine-tuning table: the HaMeR-style regressor before and
after fine-tuning on the annotated dataset, MPJPE and Procrustes-aligned
reconstruction error (PA-MPJPE) of the 21 joints in mm, on the held-out
participants.

    .venv/bin/python benchmarks/pose_finetune.py                      # default CPU scale
    .venv/bin/python benchmarks/pose_finetune.py --finetune-steps 1500 --pose-views 6000 --pose-steps 1500

The regressor is the init's `InitNet` (its PyTorch side; `pose_regressor.onnx`
is its HaMeR-interface export). "Pretrained" = trained on the init's generic
simulated views (random cameras, hands and poses: the analogue of HaMeR's
training data, not this dataset), cached under --work; "fine-tuned" = the same
net trained further on crops of the annotated dataset's training participants
(every camera), with the init build's crops, augmentation and losses. The
data is the simulated dataset of `benchmarks/pressure_tables.py` (same --work
cache), or --workspace. MPJPE is wrist-aligned; PA-MPJPE after a similarity
(Procrustes) alignment. The last line is one JSON object.

Measured 2026-12-14 (CPU, 1 thread, the 2-core machine shared with another
benchmark; 6 participants x 2 hands x 2 gestures x 24 frames, simulator
ground truth as the annotation):

    .venv/bin/python benchmarks/pose_finetune.py --participants 6 --frames 24 \
        --pose-views 400 --pose-steps 300 --finetune-steps 300

    held-out p_005, p_006         views  MPJPE mm  PA-MPJPE mm
    pretrained (all cameras)        893     49.04        14.85
    fine-tuned (all cameras)        893     15.50         4.29
    pretrained (ego)                112     24.99         9.62
    fine-tuned (ego)                112     11.90         6.09
    pretrained (exo)                781     52.48        15.60
    fine-tuned (exo)                781     16.01         4.03

Fine-tuning on the annotated dataset cuts MPJPE 3.2x and PA-MPJPE 3.5x, the
direction of the paper's table (HaMeR fine-tuned on EgoPressure); the
absolute errors are those of a small regressor pretrained for 300 steps, not
HaMeR's. 350 s of fine-tuning.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "egopressure-pressure-tables"))
    ap.add_argument("--workspace", default=None)
    ap.add_argument("--participants", type=int, default=6, help="as benchmarks/pressure_tables.py (same cache)")
    ap.add_argument("--gestures", default="index_press_high,press_palm_low")
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pose-views", type=int, default=1200)
    ap.add_argument("--pose-steps", type=int, default=600)
    ap.add_argument("--finetune-steps", type=int, default=300)
    ap.add_argument("--finetune-lr", type=float, default=5e-4)
    ap.add_argument("--frame-stride", type=int, default=1, help="use every n-th frame for fine-tuning views")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from egopressure.synth.gt_store import benchmark_workspace
    from egopressure.learn.datasets import annotated_sequences, participant_split
    from egopressure.learn.pose import RegressorSettings, annotated_pose_views, evaluate_pose_regressor, \
        finetune_pose_regressor, load_regressor, pretrain_pose_regressor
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
    import h5py

    participants = set()
    for s in seqs:
        with h5py.File(s.ingest.path, "r") as f:
            participants.add(json.loads(f.attrs["sequence_json"])["participant"]["id"])
    split = participant_split(participants)
    train_p = set(split.train) | set(split.val)
    t0 = time.perf_counter()
    rs = RegressorSettings(pretrain_views=args.pose_views, pretrain_steps=args.pose_steps, seed=args.seed,
                           finetune_steps=args.finetune_steps, finetune_lr=args.finetune_lr, threads=args.threads)
    path = pretrain_pose_regressor(work / "pose", rs, log)
    pretrained = load_regressor(path)
    t_pre = time.perf_counter() - t0
    train_views = annotated_pose_views(seqs, participants=train_p, frame_stride=args.frame_stride)
    test_views = annotated_pose_views(seqs, participants=set(split.test))
    print(f"data: {len(seqs)} sequences; fine-tune on {sorted(train_p)} ({len(train_views)} views), "
          f"test on {list(split.test)} ({len(test_views)} views)", flush=True)
    t0 = time.perf_counter()
    tuned = finetune_pose_regressor(pretrained, train_views, rs, log)
    t_ft = time.perf_counter() - t0
    # per camera group: the head-mounted camera has its own image size in the simulator
    ego_w = None
    for s in seqs[:1]:
        from egopressure.io.frames import SequenceFrames

        with SequenceFrames(s.ingest, s.sync, s.tracking) as fr:
            ego_w = fr.calibration["d"].color.width
    groups = {"all": test_views, "ego": [v for v in test_views if v.image.shape[1] == ego_w],
              "exo": [v for v in test_views if v.image.shape[1] != ego_w]}
    rows = {}
    for name, views in groups.items():
        if not views:
            continue
        rows[name] = {"pretrained": evaluate_pose_regressor(pretrained, views, rs.crop_scale),
                      "finetuned": evaluate_pose_regressor(tuned, views, rs.crop_scale)}
    print()
    print("Table: Fine-tuning results of the HaMeR-style regressor (held-out participants; mm)")
    print(f"{'':<34} {'views':>6} {'MPJPE [mm]':>11} {'Reconstruction Error [mm]':>26}")
    for name, r in rows.items():
        for label, key in (("Fine-tuned regressor", "finetuned"), ("Pretrained regressor", "pretrained")):
            e = r[key]
            print(f"{label + ' (' + name + ')':<34} {int(e['samples']):>6} {e['mpjpe_mm']:>11.2f} "
                  f"{e['pa_mpjpe_mm']:>26.2f}")
    info = torch.load(path, map_location="cpu", weights_only=True)["info"]
    print(f"pretrained: {info['kind']}, {info['views']} views, {info['steps']} steps; fine-tuned: "
          f"{args.finetune_steps} steps on {len(train_views)} annotated views")
    figures = {}
    for name, r in rows.items():
        for key in ("pretrained", "finetuned"):
            figures[f"{name}_{key}_mpjpe_mm"] = round(r[key]["mpjpe_mm"], 3)
            figures[f"{name}_{key}_pa_mpjpe_mm"] = round(r[key]["pa_mpjpe_mm"], 3)
        figures[f"{name}_test_views"] = int(r["finetuned"]["samples"])
    figures.update({"train_views": len(train_views), "pretrain_s": round(t_pre, 1), "finetune_s": round(t_ft, 1),
                    "finetune_steps": args.finetune_steps, "total_s": round(time.perf_counter() - t_all, 1)})
    print()
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
