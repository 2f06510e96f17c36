"""A tiny, structurally valid raw session for tests of the plumbing (ingest,
store, caching, flows): plausible calibration, noise images, a few frames.
Content-level tests use the rig simulator instead."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from egopressure.io.raw import MarkerLog, SequenceMeta
from egopressure.io.raw_writer import RawSessionWriter
from egopressure.rig.camera import CAMERA_TOKENS, CameraCalibration, Intrinsics, look_at, rt_to_matrix
from egopressure.rig.timing import RigTiming

COLOR_HW = (36, 64)
DEPTH_HW = (24, 32)


def tiny_calibration(scale: int = 1):
    """`scale` multiplies the image sizes and focal lengths (same field of view)."""
    from egopressure.rig.camera import RigCalibration

    cams = {}
    k = int(scale)
    for i, t in enumerate(CAMERA_TOKENS):
        color = Intrinsics(60.0 * k, 60.0 * k, 32.0 * k - 0.5, 18.0 * k - 0.5, COLOR_HW[1] * k, COLOR_HW[0] * k,
                           np.array([0.01, 0, 0, 0, 0, 0, 0, 0]))
        depth = Intrinsics(30.0 * k, 30.0 * k, 16.0 * k - 0.5, 12.0 * k - 0.5, DEPTH_HW[1] * k, DEPTH_HW[0] * k)
        d2c = rt_to_matrix(np.eye(3), np.array([0.032, 0.0, 0.0]))
        angle = 2 * np.pi * i / len(CAMERA_TOKENS)
        eye = np.array([0.5 * np.cos(angle), 0.5 * np.sin(angle), -0.4])
        R, T = look_at(eye, np.zeros(3))
        cams[t] = CameraCalibration(t, color, depth, d2c, None if t == "d" else rt_to_matrix(R, T), f"SN{i:04d}")
    return RigCalibration(cams)


def write_tiny_session(root: Path, sequences=("p_001_calibration_routine_right", "p_001_press_palm_low_right"),
                       n_frames: int = 6, seed: int = 0, drop: dict | None = None, scale: int = 1,
                       session_id: str | None = None) -> Path:
    """Write a session with `n_frames` per camera (minus `drop[token]` start frames).

    `scale` multiplies the image sizes (1: 64x36 colour, 32x24 depth; 10 makes
    ingest take seconds, for orchestration tests and benchmarks); `session_id`
    defaults to `tiny-<seed>`."""
    rng = np.random.default_rng(seed)
    w = RawSessionWriter(root, session_id or f"tiny-{seed}", rig_name="tiny-test-rig")
    timing = RigTiming()
    k = int(scale)
    color_hw, depth_hw = (COLOR_HW[0] * k, COLOR_HW[1] * k), (DEPTH_HW[0] * k, DEPTH_HW[1] * k)
    w.write_rig(tiny_calibration(k), {"markers": [{"id": str(i), "position": [0.1 * i, 0.0, 0.0]} for i in range(9)]},
                timing)
    period = timing.trigger_period_us
    for name in sequences:
        participant, hand = name.split("_")[0] + "_" + name.split("_")[1], name.rsplit("_", 1)[1]
        gesture = name[len(participant) + 1:-len(hand) - 1]
        meta = SequenceMeta(name, {"id": participant, "age": 30, "height": 175, "weight": 70, "gender": "f",
                                   "hand_side": hand, "exposure": 1, "light_tubes": 2, "sequence_name": name},
                            gesture, hand, 1, gesture == "calibration_routine")
        s = w.sequence(meta)
        origin = 1_700_000_000_000_000
        s.write_marker_log(MarkerLog(origin + 2 * period - 100, origin + (n_frames - 1) * period - 100, origin, period))
        for t in CAMERA_TOKENS:
            offset = int(rng.integers(0, 10**9))
            skip = (drop or {}).get(t, 1)
            for k in range(skip, n_frames):
                color = rng.integers(0, 255, (*color_hw, 3), dtype=np.uint8)
                depth = rng.integers(300, 900, depth_hw, dtype=np.uint16)
                ir = rng.integers(0, 3000, depth_hw, dtype=np.uint16)
                s.write_frame(t, offset + k * period, color, depth, ir)
        m = n_frames * 4
        s.write_pressure(rng.random((m, 105, 185), dtype=np.float32), origin + 8000 + np.arange(m) * 8333)
        s.close()
    return w.finish()
