"""Benchmark of the differentiable renderer (egopressure.render).

A 1538-face hand-like mesh in 7 hand-centred views of 256 x 256 (it covers
~15-30 % of each view), rendered as the pose optimization does: one
rasterization (K = 4 faces per pixel, blur_sigma = 0.5 px^2) shaded into a
soft silhouette and a hard depth map; the backward pass goes to the vertices.
Batch 1 and batch 8 frames, for the tile-binned `MeshRasterizer` and the
brute-force pixels x faces `BruteForceMeshRasterizer` (the reference ratio).

Each configuration runs in its own child process so that peak memory (CPU:
the child's peak resident set; CUDA: torch's peak allocation) belongs to it
alone; "work" memory is the peak above the resident set after setup.
Times are medians of several repeats after one warm-up (the brute force at
batch 8 runs once: it takes minutes).

    .venv/bin/python benchmarks/render.py            # CPU
    .venv/bin/python benchmarks/render.py --device cuda
    .venv/bin/python benchmarks/render.py --skip-brute-batch8

The last line is one JSON object of the figures.

Measured 2026-12-14 (CPU, 2 threads, `--skip-brute-batch8`, the 2-core
machine otherwise idle) after the rasterizer speed-up (candidate-major fine
pass without `topk`, chunked pair evaluation with a lean hand-written
backward), hand coverage 15-27 % per view:

    rasterizer   batch     fwd s  fwd+bwd s  peak MiB
    tiled            1     0.136      0.216       778
    tiled            8     1.439      1.769      1589
    brute            1    24.501     23.377       858

Every target is met: batch 1 fwd+bwd 0.22 s (< 0.3 s), 108x (fwd+bwd) and
180x (fwd) faster than the brute force (>= 10x), batch 8 peaks at 1.59 GB
(< 2 GB). Against the previous code in the same process (alternating,
medians of 9, batch 1): fwd+bwd 0.315 -> 0.203 s (0.63x) with 2 threads,
0.592 -> 0.338 s (0.54x) with 1 thread. When other jobs keep both cores
busy, 2 torch threads stall at every op (seconds per render; the new code,
with more and smaller ops, then runs ~2x slower than the old one): time
with 1 thread there.
The fitting stages use `egopressure.render.facebox.FaceBoxRasterizer` on
hand-centred crops instead (see `benchmarks/annotate.py` for their times).
No GPU was lent, so `--device cuda` is unmeasured.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SETTINGS = dict(faces_per_pixel=4, blur_sigma=0.5, tile_size=8)
IMAGE = (256, 256)
VIEWS = 7


def _scene(batch: int, device: str):
    import torch

    from egopressure.render import PinholeCameras
    from egopressure.render.testing import hand_like_mesh, ring_of_views

    verts, faces = hand_like_mesh(device=device)
    K, R, T = ring_of_views(n_views=VIEWS, image_size=IMAGE, fill=0.95)
    cams = PinholeCameras(torch.tensor(K, dtype=torch.float32, device=device),
                          torch.tensor(R, dtype=torch.float32, device=device),
                          torch.tensor(T, dtype=torch.float32, device=device), IMAGE)
    g = torch.Generator().manual_seed(0)
    # Frames of a batch differ by up to a few millimetres, as consecutive frames do.
    shift = (torch.rand(batch, 1, 3, generator=g) - 0.5) * 0.006
    return (verts[None] + shift.to(device)).contiguous(), faces, cams


def _child(method: str, batch: int, device: str, repeats: int) -> dict:
    import torch

    from egopressure.render import (
        BruteForceMeshRasterizer,
        DepthShader,
        MeshRasterizer,
        RasterSettings,
        Renderer,
        SoftSilhouetteShader,
    )

    verts, faces, cams = _scene(batch, device)
    rasterizer = (MeshRasterizer if method == "tiled" else BruteForceMeshRasterizer)(RasterSettings(**SETTINGS))
    renderer = Renderer(rasterizer, {"mask": SoftSilhouetteShader(), "depth": DepthShader()})
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def forward(v):
        out = renderer(v, faces, cams)
        return out["mask"].sum() + out["depth"].sum()

    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB (Linux: KiB)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    with torch.no_grad():
        coverage = (renderer(verts[:1], faces, cams)["depth"] > 0).float().mean(dim=(0, 2, 3)).tolist()
    fwd, fwd_bwd = [], []
    for i in range(repeats + 1):
        v = verts.clone().requires_grad_()
        sync()
        t0 = time.perf_counter()
        with torch.no_grad():
            forward(v)
        sync()
        t1 = time.perf_counter()
        forward(v).backward()
        sync()
        t2 = time.perf_counter()
        if i > 0 or repeats == 0:  # the first run warms up
            fwd.append(t1 - t0)
            fwd_bwd.append(t2 - t1)
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {
        "method": method, "batch": batch, "device": device, "threads": torch.get_num_threads(),
        "fwd_s": statistics.median(fwd), "fwd_bwd_s": statistics.median(fwd_bwd), "runs": len(fwd),
        "peak_rss_mib": peak_rss, "work_rss_mib": peak_rss - base_rss,
        "coverage": coverage,
    }
    if device.startswith("cuda"):
        out["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def _run_child(method: str, batch: int, device: str, repeats: int) -> dict:
    cmd = [sys.executable, __file__, "--child", method, str(batch), "--device", device, "--repeats", str(repeats)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if res.returncode != 0:
        raise RuntimeError(f"benchmark child {method} batch {batch} failed:\n{res.stderr}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats of the tiled rasterizer")
    ap.add_argument("--brute-repeats", type=int, default=3, help="timed repeats of the brute force at batch 1")
    ap.add_argument("--skip-brute-batch8", action="store_true", help="brute force only at batch 1")
    ap.add_argument("--child", nargs=2, metavar=("METHOD", "BATCH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    if args.child:
        print(json.dumps(_child(args.child[0], int(args.child[1]), args.device, args.repeats)))
        return

    runs = {}
    for method, batch, repeats in [("tiled", 1, args.repeats), ("tiled", 8, args.repeats),
                                   ("brute", 1, args.brute_repeats), ("brute", 8, 0)]:
        if method == "brute" and batch == 8 and args.skip_brute_batch8:
            continue
        runs[(method, batch)] = r = _run_child(method, batch, args.device, repeats)
        print(f"  {method:5s} batch {batch}: fwd {r['fwd_s']:.3f} s, fwd+bwd {r['fwd_bwd_s']:.3f} s, "
              f"peak {r['peak_rss_mib']:.0f} MiB ({r['runs']} runs)", file=sys.stderr, flush=True)

    cov = runs[("tiled", 1)]["coverage"]
    print(f"egopressure.render, {VIEWS} views x {IMAGE[0]} x {IMAGE[1]}, 1538-face hand-like mesh, "
          f"settings {SETTINGS}, device {args.device}, {runs[('tiled', 1)]['threads']} threads")
    print("hand coverage per view: " + ", ".join(f"{c:.0%}" for c in cov))
    print(f"{'rasterizer':12s} {'batch':>5s} {'fwd s':>9s} {'fwd+bwd s':>10s} {'peak MiB':>9s} {'work MiB':>9s} "
          f"{'runs':>5s}")
    for (method, batch), r in runs.items():
        print(f"{method:12s} {batch:5d} {r['fwd_s']:9.3f} {r['fwd_bwd_s']:10.3f} {r['peak_rss_mib']:9.0f} "
              f"{r['work_rss_mib']:9.0f} {r['runs']:5d}")
    figures = {"views": VIEWS, "image_px": IMAGE[0], "faces": 1538, "faces_per_pixel": SETTINGS["faces_per_pixel"],
               "coverage_mean_fraction": round(sum(cov) / len(cov), 4)}
    for (method, batch), r in runs.items():
        figures[f"{method}_b{batch}_fwd_s"] = round(r["fwd_s"], 4)
        figures[f"{method}_b{batch}_fwd_bwd_s"] = round(r["fwd_bwd_s"], 4)
        figures[f"{method}_b{batch}_peak_rss_mib"] = round(r["peak_rss_mib"], 1)
        figures[f"{method}_b{batch}_work_rss_mib"] = round(r["work_rss_mib"], 1)
        if "peak_cuda_mib" in r:
            figures[f"{method}_b{batch}_peak_cuda_mib"] = round(r["peak_cuda_mib"], 1)
    for batch in (1, 8):
        if ("brute", batch) in runs:
            t, b = runs[("tiled", batch)], runs[("brute", batch)]
            figures[f"speedup_b{batch}_fwd_x"] = round(b["fwd_s"] / t["fwd_s"], 1)
            figures[f"speedup_b{batch}_fwd_bwd_x"] = round(b["fwd_bwd_s"] / t["fwd_bwd_s"], 1)
            print(f"tiled vs brute force, batch {batch}: fwd {figures[f'speedup_b{batch}_fwd_x']}x, "
                  f"fwd+bwd {figures[f'speedup_b{batch}_fwd_bwd_x']}x faster")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
