"""The representation floor of the simulator's fine hand.

    .venv/bin/python benchmarks/hand_floor.py [--steps 1000] [--poses flat,index_point,cupped,fist] [--side right]

Fits the fitter's 778-vertex model (45-D articulation, orientation,
translation, shared betas) to the fine hand (`egopressure.synth.fine_hand`)
in the named poses, started from the true driving parameters
(`egopressure.synth.representation_floor`). Prints one row per pose (two-way
mean surface distance after the fit, mm), then the overall figures, and as
the last line one JSON object (units in the key names). No fit of the
pipeline can be expected to beat this floor against a fine session's ground
truth.

Measured (right hand, defaults, 1000 steps, 25 s on the shared 2-core
machine, one torch thread): flat 1.18, index_point 1.17, cupped 1.19, fist
1.23, mean 1.19 mm (2.41 mm at the driving parameters); 1.16 mm at 3000
steps. The keypoints after the fit: MPJPE 5.55 mm, tips 4.38 mm (the fine
hand's rotation centres and nail-tip points are not the fitter's joints and
tip vertices), a floor of the QA's keypoint errors on a fine session too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> dict:
    from egopressure.synth.representation_floor import (BETAS_LR_FACTOR, DEFAULT_POSES, DEFAULT_STEPS,
                                                        representation_floor)

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    ap.add_argument("--betas-lr-factor", type=float, default=BETAS_LR_FACTOR,
                    help="the betas' learning rate relative to the pose's")
    ap.add_argument("--poses", default=",".join(DEFAULT_POSES))
    ap.add_argument("--side", choices=("right", "left"), default="right")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (default 1: the fit is small, a few 778-vertex meshes)")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    poses = tuple(p for p in a.poses.split(",") if p)
    t0 = time.perf_counter()
    r = representation_floor(poses, side=a.side, steps=a.steps, betas_lr_factor=a.betas_lr_factor)
    wall = time.perf_counter() - t0
    print(f"{'pose':<16} {'after fit (mm)':>15}")
    for name, d in zip(r.poses, r.per_frame_mm):
        print(f"{name:<16} {d:>15.3f}")
    print(f"{'mean':<16} {r.mean_mm:>15.3f}   (fitted->fine {r.fitted_to_true_mm:.3f}, fine->fitted "
          f"{r.true_to_fitted_mm:.3f}; at the driving parameters {r.start_mean_mm:.3f}; {a.steps} steps, {wall:.0f} s)")
    print(f"keypoints after the fit: MPJPE {r.mpjpe_mm:.2f} mm, tips {r.tips_mm:.2f} mm (at the driving parameters "
          f"{r.start_mpjpe_mm:.2f}, {r.start_tips_mm:.2f}): the fine hand's joints and nail-tip points are not the "
          f"fitter's keypoints")
    out = {"representation_floor_mean_mm": round(r.mean_mm, 3),
           "fitted_to_fine_mean_mm": round(r.fitted_to_true_mm, 3),
           "fine_to_fitted_mean_mm": round(r.true_to_fitted_mm, 3),
           "start_mean_mm": round(r.start_mean_mm, 3), "keypoints_mpjpe_mm": round(r.mpjpe_mm, 3),
           "keypoints_tips_mm": round(r.tips_mm, 3), "start_keypoints_mpjpe_mm": round(r.start_mpjpe_mm, 3),
           "start_keypoints_tips_mm": round(r.start_tips_mm, 3), "steps": a.steps, "betas_lr_factor": a.betas_lr_factor,
           "poses": list(r.poses),
           "wall_s": round(wall, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
