"""The representation floor of the simulator's fine hand.

    .venv/bin/python benchmarks/hand_floor.py [--steps 300] [--poses flat,index_point,cupped,fist] [--side right]

Fits the fitter's 778-vertex model (45-D articulation, orientation,
translation, shared betas) to the fine hand (`egopressure.synth.fine_hand`)
in the named poses, started from the true driving parameters
(`egopressure.synth.representation_floor`). Prints one row per pose (two-way
mean surface distance before and after the fit, mm), then the overall
figures, and as the last line one JSON object (units in the key names).
No fit of the pipeline can be expected to beat this floor against a fine
session's ground truth.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> dict:
    from egopressure.synth.representation_floor import DEFAULT_POSES, representation_floor

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--poses", default=",".join(DEFAULT_POSES))
    ap.add_argument("--side", choices=("right", "left"), default="right")
    a = ap.parse_args(argv)
    poses = tuple(p for p in a.poses.split(",") if p)
    t0 = time.perf_counter()
    r = representation_floor(poses, side=a.side, steps=a.steps)
    wall = time.perf_counter() - t0
    print(f"{'pose':<16} {'after fit (mm)':>15}")
    for name, d in zip(r.poses, r.per_frame_mm):
        print(f"{name:<16} {d:>15.3f}")
    print(f"{'mean':<16} {r.mean_mm:>15.3f}   (fitted->fine {r.fitted_to_true_mm:.3f}, fine->fitted "
          f"{r.true_to_fitted_mm:.3f}; at the driving parameters {r.start_mean_mm:.3f}; {a.steps} steps, {wall:.0f} s)")
    out = {"representation_floor_mean_mm": round(r.mean_mm, 3),
           "fitted_to_fine_mean_mm": round(r.fitted_to_true_mm, 3),
           "fine_to_fitted_mean_mm": round(r.true_to_fitted_mm, 3),
           "start_mean_mm": round(r.start_mean_mm, 3), "steps": a.steps, "poses": list(r.poses),
           "wall_s": round(wall, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
