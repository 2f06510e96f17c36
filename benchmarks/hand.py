"""Hand model speed: synthetic build, LBS forward / forward+backward, self-intersection check.

    .venv/bin/python benchmarks/hand.py [--repeats 20]

Times are medians over repeats (after a warm-up), float32 unless stated, on
the CPU and, when one is present, on CUDA. CPU rows also give the process CPU
time per call (single torch thread by default), which stays meaningful on a
loaded machine where wall time does not. Target: B = 8 forward+backward in a
few ms on the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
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


def _median_time(fn, repeats: int, sync=lambda: None) -> tuple[float, float]:
    """Median wall time and median process CPU time (s) of ``fn`` over ``repeats`` calls."""
    fn()
    sync()
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        sync()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def bench_forward(layer: HandLayer, batch: int, device: str, dtype, repeats: int,
                  backward: bool) -> tuple[float, float]:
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
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads on the CPU")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    t = time.perf_counter()
    from egopressure.hand.synthetic import synthetic_hand

    model = synthetic_hand("right")
    build_s = time.perf_counter() - t
    layer = HandLayer(model)

    rows = [("synthetic_hand('right') build (cold, incl. PCA)", build_s, None)]
    figures = {"synthetic_build_s": build_s}
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        for batch in (1, 8, 64):
            for backward in (False, True):
                wall, cpu = bench_forward(layer, batch, device, torch.float32, args.repeats, backward)
                what = "fwd_bwd" if backward else "fwd"
                rows.append((f"{device} float32 B={batch} {what.replace('_', '+')}", wall, cpu if device == "cpu" else None))
                figures[f"{device}_b{batch}_{what}_s"] = wall
                if device == "cpu":
                    figures[f"cpu_b{batch}_{what}_cpu_time_s"] = cpu
        wall, cpu = bench_forward(layer, 8, device, torch.float64, args.repeats, True)
        rows.append((f"{device} float64 B=8 fwd+bwd", wall, cpu if device == "cpu" else None))
        figures[f"{device}_b8_fwd_bwd_f64_s"] = wall

    fist = torch.as_tensor(np.concatenate([np.zeros(3), named_pose("fist")]))[None]
    verts = layer(torch.zeros(1, 10, dtype=torch.float64), fist).vertices[0].numpy()
    wall, cpu = _median_time(lambda: mesh.self_intersections(verts, model.faces), max(3, args.repeats // 4))
    rows.append(("self_intersections (fist, 1538 faces)", wall, cpu))
    figures["self_intersections_s"] = wall

    width = max(len(r[0]) for r in rows)
    print(f"torch threads: {torch.get_num_threads()}; load average: {os.getloadavg()[0]:.1f}")
    print(f"{'what'.ljust(width)}   wall (ms)   cpu (ms)")
    for name, sec, cpu in rows:
        cpu_s = f"{cpu * 1e3:9.3f}" if cpu is not None else "        -"
        print(f"{name.ljust(width)}  {sec * 1e3:9.3f}  {cpu_s}")
    print(json.dumps({k: round(v, 6) for k, v in figures.items()}))


if __name__ == "__main__":
    main()
