"""Forward+backward time per batch and parameter counts of the pressure models
on this machine (CPU unless a GPU is present), at realistic input sizes:

- PressureVisionNet (+ 2.5D keypoints, light presets; the paper preset differs
  from RGB only in the first conv): 384 x 480 (H x W) image crops, the
  paper's 480 x 384 input, loss = force-class cross-entropy.
- PressureFormer: 256 x 192 hand crops (HaMeR's ViT input), 778 vertices,
  224 x 224 UV map, loss = w1 * L_c (no renderer: L_p not included).

Times are medians over `--repeats` timed iterations after `--warmup` untimed
ones; heavy presets (> 200 M parameters) run `--heavy-repeats` iterations with
no warmup. The CPU is shared with other work: the 1-minute load average is
printed with the figures. The last line is one JSON object.

    .venv/bin/python benchmarks/learn_models.py [--batch 4] [--only pressure_former/tiny ...]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from egopressure.learn.models import (
    PressureFormerLoss,
    build_model,
    force_class_cross_entropy,
    synthetic_uv_layout,
)
from egopressure.hand.uv import rasterize_uv_layout

ENTRIES = [
    ("pressure_vision_net", "paper"),
    ("pressure_vision_net", "light"),
    ("pressure_vision_net", "mobile"),
    ("pressure_vision_net_keypoints", "light"),
    ("pressure_vision_net_keypoints", "mobile"),
    ("pressure_former", "tiny"),
    ("pressure_former", "small"),
    ("pressure_former", "paper"),
]
HEAVY_PARAMS = 200_000_000


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def bench(name: str, preset: str, batch: int, repeats: int, warmup: int, heavy_repeats: int, device, layout):
    torch.manual_seed(0)
    t0 = time.perf_counter()
    model = build_model(name, preset, uv_layout=layout if name == "pressure_former" else None).to(device)
    build_s = time.perf_counter() - t0
    params = sum(p.numel() for p in model.parameters())
    g = torch.Generator().manual_seed(0)
    if name == "pressure_former":
        h, w = model.cfg.backbone_image_size
        s = model.cfg.uv_size
        batch_data = {"image": torch.rand(batch, 3, h, w, generator=g),
                      "vertices": torch.randn(batch, 778, 3, generator=g) * 0.04 + torch.tensor([0.0, 0.0, 0.45]),
                      "uv_pressure": torch.rand(batch, s, s, generator=g) * 30}
        loss_fn = PressureFormerLoss()
        size = f"{h}x{w}"

        def forward(m, b):
            return m(b["image"], b["vertices"]).uv_logits
    else:
        c = model.cfg.in_channels
        h, w = 384, 480
        batch_data = {"image": torch.rand(batch, c, h, w, generator=g),
                      "pressure": torch.rand(batch, h, w, generator=g) * 30}
        size = f"{h}x{w}"

        def loss_fn(m, b):
            return force_class_cross_entropy(m(b["image"]), b["pressure"]), {}

        def forward(m, b):
            return m(b["image"])
    batch_data = {k: v.to(device) for k, v in batch_data.items()}
    heavy = params > HEAVY_PARAMS
    n_rep, n_warm = (heavy_repeats, 0) if heavy else (repeats, warmup)

    model.train()
    times = []
    for i in range(n_warm + n_rep):
        model.zero_grad(set_to_none=True)
        _sync(device)
        t = time.perf_counter()
        loss, _ = loss_fn(model, batch_data)
        loss.backward()
        _sync(device)
        if i >= n_warm:
            times.append(time.perf_counter() - t)
    model.zero_grad(set_to_none=True)
    model.eval()
    fwd = []
    with torch.no_grad():
        for i in range(n_warm + n_rep):
            _sync(device)
            t = time.perf_counter()
            forward(model, batch_data)
            _sync(device)
            if i >= n_warm:
                fwd.append(time.perf_counter() - t)
    return {"name": name, "preset": preset, "input": size, "params": params, "build_s": build_s,
            "fwd_bwd_s": statistics.median(times), "fwd_bwd_min_s": min(times), "fwd_s": statistics.median(fwd),
            "repeats": n_rep, "warmup": n_warm}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--heavy-repeats", type=int, default=1)
    ap.add_argument("--only", nargs="*", default=None, help="entries as name/preset")
    args = ap.parse_args()
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    entries = ENTRIES if not args.only else [tuple(e.split("/")) for e in args.only]

    layout = synthetic_uv_layout()
    t = time.perf_counter()
    rasterize_uv_layout(layout, 224)
    uv_raster_s = time.perf_counter() - t

    rows = []
    for name, preset in entries:
        rows.append(bench(name, preset, args.batch, args.repeats, args.warmup, args.heavy_repeats, device, layout))
        r = rows[-1]
        print(f"  done {name}/{preset}: {r['fwd_bwd_s']:.2f} s", flush=True)

    load1 = os.getloadavg()[0]
    dev = torch.cuda.get_device_name() if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"\nPressure models, batch {args.batch}, {dev}, torch {torch.__version__}, load avg (1 min) {load1:.2f}")
    head = f"{'model':<32}{'preset':<8}{'input HxW':<11}{'params (M)':>11}{'fwd+bwd s':>11}{'min s':>8}{'fwd s':>8}{'n':>3}"
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['name']:<32}{r['preset']:<8}{r['input']:<11}{r['params'] / 1e6:>11.2f}{r['fwd_bwd_s']:>11.3f}"
              f"{r['fwd_bwd_min_s']:>8.3f}{r['fwd_s']:>8.3f}{r['repeats']:>3}")
    print(f"UV layout rasterization (synthetic, {len(layout.faces)} faces, 224 x 224): {uv_raster_s:.3f} s")
    figures: dict[str, float | int | str] = {"batch": args.batch, "device": dev, "load_avg_1min": round(load1, 2),
                                             "uv_rasterize_224_s": round(uv_raster_s, 4)}
    for r in rows:
        key = f"{r['name']}.{r['preset']}"
        figures[f"{key}.params"] = r["params"]
        figures[f"{key}.fwd_bwd_s"] = round(r["fwd_bwd_s"], 4)
        figures[f"{key}.fwd_s"] = round(r["fwd_s"], 4)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
