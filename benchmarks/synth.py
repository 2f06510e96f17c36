"""Rig simulator speed and memory.

    .venv/bin/python benchmarks/synth.py [--frames 12] [--repeats 1] [--workers 2] [--skip-session]
                                         [--keep DIR]   (keep the last demo session, write its contact sheet)

1. Seconds per simulated frame (one trigger pulse rendered by all 8 cameras:
   colour + mask, depth + IR, JPEG encoding) at the default resolution, in
   this process, median over `--frames` frames of the demo's index press
   (warm: backgrounds and sampling maps built), as wall and CPU time.
2. The default demo session (`SimConfig()`: calibration routine +
   press_palm_low + index_press_high, 60 frames each): wall time, CPU time
   and peak memory (max RSS of this process and of its rendering workers),
   median over `--repeats` runs, each in a fresh subprocess.

Targets: the demo session in under 2 minutes on 2 cores, peak memory under
4 GB. The machine may be shared: wall times then exceed CPU / cores, so both
are printed. The last line is one JSON object of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

_CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {root!r})
from egopressure.synth import SimConfig, simulate_session
cfg = SimConfig(workers={workers})
t0, c0 = time.perf_counter(), time.process_time()
simulate_session({out!r}, cfg)
wall = time.perf_counter() - t0
me = resource.getrusage(resource.RUSAGE_SELF)
ch = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({{"wall_s": wall, "cpu_s": me.ru_utime + me.ru_stime + ch.ru_utime + ch.ru_stime,
                  "maxrss_self_mb": me.ru_maxrss / 1024, "maxrss_children_mb": ch.ru_maxrss / 1024}}))
"""


def per_frame(n_frames: int) -> dict:
    import numpy as np

    from egopressure.rig.camera import CAMERA_TOKENS, rt_to_matrix
    from egopressure.rig.markers import default_marker_layout
    from egopressure.rig.timing import RigTiming
    from egopressure.synth.config import SimConfig
    from egopressure.synth.frames import FrameJob, RenderContext, render_frame
    from egopressure.synth.imaging import NoiseParams
    from egopressure.synth.rig import make_rig_calibration
    from egopressure.synth.session import _Participant, plan_sequence, plan_sequences

    cfg = SimConfig()
    calib = make_rig_calibration(cfg.seed, cfg.color_scale, cfg.depth_scale, cfg.distortion)
    ctx = RenderContext(calib, default_marker_layout().positions, cfg.seed, NoiseParams(), cfg.jpeg_quality)
    spec = plan_sequences(cfg)[2]  # index_press_high
    part = _Participant(cfg, 0)
    t0 = time.perf_counter()
    plan = plan_sequence(cfg, spec, part, RigTiming(), 0)
    plan_s = time.perf_counter() - t0
    h = part.hands["right"]
    ks = np.linspace(5, spec.n_frames - 5, n_frames).round().astype(int)

    def job(k):
        sv, sf = h["sleeve"].build(plan.deformed[k])
        return FrameJob(spec.index, int(k), part.texture, plan.deformed[k], h["rig"].faces, h["appearance"].albedo,
                        h["appearance"].ir_albedo, sv, sf, rt_to_matrix(plan.ego_R[k], plan.ego_T[k]),
                        bool(plan.clock.marker_lit(k)), CAMERA_TOKENS)

    render_frame(ctx, job(ks[0]))  # warm-up: sampling maps, static backgrounds
    walls, cpus = [], []
    for k in ks:
        j = job(k)
        t, c = time.perf_counter(), time.process_time()
        render_frame(ctx, j)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return {"frame_wall_s": statistics.median(walls), "frame_cpu_s": statistics.median(cpus),
            "plan_sequence_s": plan_s, "frames": n_frames}


def demo_session(repeats: int, workers: int, keep: str | None = None) -> dict:
    runs = []
    for i in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(keep, "demo") if keep and i == repeats - 1 else os.path.join(tmp, "demo")
            code = _CHILD.format(root=str(ROOT), workers=workers, out=out)
            res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
            runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    if keep:
        from egopressure.synth.contact_sheet import write_contact_sheet

        write_contact_sheet(os.path.join(keep, "demo"), os.path.join(keep, "demo_contact_sheet.png"))
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    med["peak_rss_mb"] = max(med["maxrss_self_mb"], med["maxrss_children_mb"])
    med["repeats"] = repeats
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12, help="frames timed for the per-frame figure")
    ap.add_argument("--repeats", type=int, default=1, help="demo sessions generated (median)")
    ap.add_argument("--workers", type=int, default=2, help="rendering processes of the demo session")
    ap.add_argument("--skip-session", action="store_true", help="only the per-frame figure")
    ap.add_argument("--keep", default=None, help="folder to keep the (last) demo session and its contact sheet in")
    args = ap.parse_args()
    load = os.getloadavg()[0]
    f = per_frame(args.frames)
    rows = [("per frame, 8 cameras, default resolution (wall)", f"{f['frame_wall_s']:.3f} s"),
            ("per frame, 8 cameras, default resolution (CPU)", f"{f['frame_cpu_s']:.3f} s"),
            ("plan one 60-frame sequence (motion, contact, pressure)", f"{f['plan_sequence_s']:.2f} s")]
    figures = {"frame_8cam_wall_s": round(f["frame_wall_s"], 4), "frame_8cam_cpu_s": round(f["frame_cpu_s"], 4),
               "plan_sequence_60f_s": round(f["plan_sequence_s"], 3)}
    if not args.skip_session:
        d = demo_session(args.repeats, args.workers, args.keep)
        rows += [(f"demo session (3 x 60 frames, {args.workers} workers): wall", f"{d['wall_s']:.1f} s"),
                 ("demo session: CPU (all processes)", f"{d['cpu_s']:.1f} s"),
                 ("demo session: peak RSS (largest process)", f"{d['peak_rss_mb']:.0f} MB"),
                 ("  main process / largest worker", f"{d['maxrss_self_mb']:.0f} / {d['maxrss_children_mb']:.0f} MB")]
        figures.update({"demo_session_wall_s": round(d["wall_s"], 2), "demo_session_cpu_s": round(d["cpu_s"], 2),
                        "demo_peak_rss_mb": round(d["peak_rss_mb"], 1), "demo_workers": args.workers,
                        "demo_repeats": args.repeats})
    rows.append(("load average at start (1 min)", f"{load:.1f}"))
    figures["load_avg_1min"] = round(load, 2)
    w = max(len(r[0]) for r in rows)
    print(f"{'figure':<{w}}  value")
    print("-" * (w + 12))
    for name, val in rows:
        print(f"{name:<{w}}  {val}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
