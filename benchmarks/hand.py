"""Hand model speed: synthetic build, LBS forward / forward+backward, self-intersection check.

    .venv/bin/python benchmarks/hand.py [--repeats 20]

Times are medians over repeats (after a warm-up), float32 unless stated, on
the CPU and, when one is present, on CUDA. Target: B = 8 forward+backward in a
few ms on the CPU.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from egopressure.hand import mesh  # noqa: E402
from egopressure.hand.lbs import HandLayer  # noqa: E402
from egopressure.hand.poses import named_pose  # noqa: E402


def _median_time(fn, repeats: int, sync=lambda: None) -> float:
    fn()
    sync()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_forward(layer: HandLayer, batch: int, device: str, dtype, repeats: int, backward: bool) -> float:
    rng = np.random.default_rng(0)
    betas = torch.as_tensor(rng.normal(size=(batch, 10)), dtype=dtype, device=device)
    pose = torch.as_tensor(rng.normal(size=(batch, 48)) * 0.5, dtype=dtype, device=device)
    transl = torch.zeros(batch, 3, dtype=dtype, device=device)
    disp = torch.zeros(batch, 778, dtype=dtype, device=device)
    if backward:
        for x in (betas, pose, transl, disp):
            x.requires_grad_(True)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def run():
        out = layer(betas, pose, transl=transl, displacement=disp)
        if backward:
            (out.vertices.square().sum() + out.keypoints.sum()).backward()

    return _median_time(run, repeats, sync)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))

    t = time.perf_counter()
    from egopressure.hand.synthetic import synthetic_hand

    model = synthetic_hand("right")
    build_s = time.perf_counter() - t
    layer = HandLayer(model)

    rows = [("synthetic_hand('right') build (cold, incl. PCA)", build_s)]
    figures = {"synthetic_build_s": build_s}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        for batch in (1, 8, 64):
            for backward in (False, True):
                dt = bench_forward(layer, batch, device, torch.float32, args.repeats, backward)
                what = "fwd+bwd" if backward else "fwd"
                rows.append((f"{device} float32 B={batch} {what}", dt))
                figures[f"{device}_b{batch}_{'fwd_bwd' if backward else 'fwd'}_s"] = dt
        dt = bench_forward(layer, 8, device, torch.float64, args.repeats, True)
        rows.append((f"{device} float64 B=8 fwd+bwd", dt))
        figures[f"{device}_b8_fwd_bwd_f64_s"] = dt

    fist = torch.as_tensor(np.concatenate([np.zeros(3), named_pose("fist")]))[None]
    verts = layer(torch.zeros(1, 10, dtype=torch.float64), fist).vertices[0].numpy()
    dt = _median_time(lambda: mesh.self_intersections(verts, model.faces), max(3, args.repeats // 4))
    rows.append(("self_intersections (fist, 1538 faces)", dt))
    figures["self_intersections_s"] = dt

    width = max(len(r[0]) for r in rows)
    print(f"{'what'.ljust(width)}  time")
    for name, sec in rows:
        print(f"{name.ljust(width)}  {sec * 1e3:9.3f} ms")
    print(json.dumps({k: round(v, 6) for k, v in figures.items()}))


if __name__ == "__main__":
    main()
