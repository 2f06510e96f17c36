"""Throughput of the sync and head-tracking stages on synthetic data.

Sync: a synthetic recording with 300 timeline frames (10 s) x 8 cameras, every
IR stream at the ego IR resolution (320 x 288), markers hidden by the hand in
some views, a 120 Hz pad. Tracking: 300 head-camera IR frames (320 x 288,
fx ~ 252 px, mild distortion) with hidden markers and spurious blobs.

Frames per second are timeline frames per second (for sync, each frame is
8 camera frames and a pad grid); real time is 30 fps. Medians over repeats;
the wall-clock figures depend on what else the (shared) machine runs, the
CPU-time figures (process time / workers) less so.

    .venv/bin/python benchmarks/tracking.py [--frames 300] [--repeats 3] [--workers 2] [--no-prediction]

`--no-prediction` runs the full marker search on every frame: the baseline of the
identification by the previous frame's pose (`TrackingConfig.prediction`, the default).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # the synthetic rig of the tests

from egopressure.rig.markers import default_marker_layout  # noqa: E402
from egopressure.sync import synchronize  # noqa: E402
from egopressure.tracking import TrackStatus, track_head  # noqa: E402
from sync.sync_synth import make_session  # noqa: E402
from tracking.marker_synth import ego_calibration, ego_sequence, rotation_error_deg  # noqa: E402


def timed(fn, repeats: int) -> tuple[float, float, object]:
    """Median wall and CPU (process) seconds of `fn()` over `repeats` runs, and its last result."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return float(np.median(walls)), float(np.median(cpus)), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300, help="timeline frames (30 Hz)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2, help="threads (the target machine has 2 cores)")
    ap.add_argument("--no-prediction", action="store_true",
                    help="tracking: the full marker search on every frame (no prediction from the previous pose)")
    args = ap.parse_args()
    F, W = args.frames, args.workers

    t = time.perf_counter()
    session = make_session(n_lit=F, seed=0, before=10, after=6, static_hw=(288, 320))
    gen_sync = time.perf_counter() - t
    sync_wall, sync_cpu, res = timed(
        lambda: synchronize(session.cameras, session.pad, session.log, session.layout, workers=W), args.repeats)
    n_cam_frames = sum(len(s.device_timestamps_us) for s in session.cameras.values())
    aligned = all(np.array_equal(res.frame_timestamps_us[t], session.true_os_us(t)) for t in session.cameras)

    t = time.perf_counter()
    seq = ego_sequence(F, seed=0)
    gen_track = time.perf_counter() - t
    layout, calib = default_marker_layout(), ego_calibration()
    from egopressure.tracking.config import TrackingConfig

    tcfg = TrackingConfig.model_validate({"prediction": {"enabled": not args.no_prediction}})
    trk_wall, trk_cpu, tr = timed(lambda: track_head(seq.ir, calib, layout, cfg=tcfg, workers=W), args.repeats)
    ok = tr.status == TrackStatus.TRACKED
    rot = rotation_error_deg(tr.ego_R, seq.R)
    trans = np.linalg.norm(tr.ego_T - seq.T, axis=1) * 1000

    figures = {
        "sync_fps": F / sync_wall,
        "sync_cpu_fps": F * W / max(sync_cpu, 1e-9) if W > 1 else F / max(sync_cpu, 1e-9),
        "sync_camera_frames_per_s": n_cam_frames / sync_wall,
        "tracking_fps": F / trk_wall,
        "tracking_cpu_fps": F * W / max(trk_cpu, 1e-9) if W > 1 else F / max(trk_cpu, 1e-9),
        "tracked_fraction": float(ok.mean()),
        "tracking_mean_reprojection_px": float(np.mean(tr.reprojection_error_px[ok])),
        "tracking_median_rotation_error_deg": float(np.median(rot[ok])),
        "tracking_median_translation_error_mm": float(np.median(trans[ok])),
        "frames": F,
        "workers": W,
        "tracking_prediction": not args.no_prediction,
        "repeats": args.repeats,
    }
    rt = 30.0
    print(f"{'stage':<10}{'frames':>8}{'wall s':>10}{'fps':>10}{'x real time':>13}{'cpu fps':>10}")
    print(f"{'sync':<10}{F:>8}{sync_wall:>10.3f}{figures['sync_fps']:>10.0f}{figures['sync_fps'] / rt:>13.1f}"
          f"{figures['sync_cpu_fps']:>10.0f}")
    print(f"{'tracking':<10}{F:>8}{trk_wall:>10.3f}{figures['tracking_fps']:>10.0f}"
          f"{figures['tracking_fps'] / rt:>13.1f}{figures['tracking_cpu_fps']:>10.0f}")
    print(f"sync: {n_cam_frames} camera frames of 8 cameras at 320 x 288, all frames aligned: {aligned} "
          f"(data generated in {gen_sync:.1f} s)")
    print(f"tracking: {ok.mean():.1%} tracked, mean reprojection {figures['tracking_mean_reprojection_px']:.3f} px, "
          f"median rotation error {figures['tracking_median_rotation_error_deg']:.3f} deg, "
          f"translation {figures['tracking_median_translation_error_mm']:.3f} mm (data generated in {gen_track:.1f} s)")
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in figures.items()}))


if __name__ == "__main__":
    main()
