"""A synthetic recording for the sync tests (and the benchmark): eight cameras
on one trigger with random device-clock offsets, 1-3 missing start frames and
occasional drops, markers lit from the first exposure at or after t0 to the
last before t1, and a 120 Hz pad with an 8 ms sensor delay. Everything the
true timeline needs is kept beside the streams.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from egopressure.rig.camera import CAMERA_TOKENS, CameraCalibration, Intrinsics, matrix_to_rt, rt_to_matrix
from egopressure.rig.markers import MarkerLayout, default_marker_layout
from egopressure.rig.pad import GRID_COLS, GRID_ROWS, PAD_SENSOR_DELAY_US
from egopressure.sync import CameraStream, PadStream
from tracking.marker_synth import IRScene, ego_calibration, ego_path, render_ir, small_rotation, view_pose

PERIOD_US = 33333
PAD_PERIOD_US = 1e6 / 120.0


@dataclass(frozen=True)
class MarkerLog:
    t0_us: int
    t1_us: int
    trigger_origin_us: int
    trigger_period_us: int


def static_calibration(token: str, depth: Intrinsics, rng: np.random.Generator) -> CameraCalibration:
    """A static camera around the pad looking at it (depth sensor pose from
    `view_pose`, colour 32 mm aside)."""
    i = int(token)
    R_d, T_d = view_pose(360.0 * i / 7 + rng.uniform(-10, 10), rng.uniform(40, 70), rng.uniform(0.7, 1.0),
                         rng.uniform(-10, 10), np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0]))
    d2c = rt_to_matrix(small_rotation(-6.0, 0.2, 0.1), np.array([-0.032, -0.002, 0.004]))
    w2c = d2c @ rt_to_matrix(R_d, T_d)
    color = Intrinsics(depth.fx * 2, depth.fy * 2, 2 * depth.cx + 0.5, 2 * depth.cy + 0.5, 2 * depth.width,
                       2 * depth.height)
    return CameraCalibration(token, color, depth, d2c, w2c, f"SYN-{token}")


@dataclass
class SyncSession:
    """The streams and their ground truth."""

    cameras: dict[str, CameraStream]
    pad: PadStream
    log: MarkerLog
    layout: MarkerLayout
    exposure_delay_us: dict[str, int]
    true_exposure_index: dict[str, np.ndarray]  # token -> (N,) trigger pulse of each received frame
    pad_applied_us: np.ndarray  # (M,) OS time the pressure of each pad frame was applied
    clock_offset_us: dict[str, int]  # device tick = OS exposure time + offset
    extras: dict = field(default_factory=dict)

    def true_os_us(self, token: str) -> np.ndarray:
        return (self.log.trigger_origin_us + self.true_exposure_index[token] * PERIOD_US
                + self.exposure_delay_us[token])


def make_session(n_lit: int = 60, seed: int = 0, before: int = 12, after: int = 8,
                 static_hw: tuple[int, int] = (144, 160), drop_rate: float = 0.02,
                 start_drops: dict[str, int] | None = None, extra_drops: dict[str, list[int]] | None = None,
                 lit_in: dict[str, bool] | None = None, hidden_rate: float = 0.15,
                 keep_transitions: bool = True, scene: IRScene = IRScene(flux=6e5),
                 t0_phase_us: int | None = None) -> SyncSession:
    """A recording: `before` exposures before t0 (~300 ms), `n_lit` exposures
    with the markers on, `after` exposures after t1.

    - `start_drops`: token -> missing start exposures (default random 1-3).
    - `extra_drops`: token -> exposure offsets (from the recording start) dropped.
    - `drop_rate`: random drops elsewhere (kept away from the switch
      exposures when `keep_transitions`).
    - `lit_in`: token -> False renders that camera's markers dark throughout.
    - `hidden_rate`: probability that the hand hides a marker in a frame.
    - `t0_phase_us`: t0 this long after a trigger pulse (default random, clear
      of every camera's exposure delay).
    """
    rng = np.random.default_rng(seed)
    layout = default_marker_layout()
    origin = 1_765_700_000_000_000 + int(rng.integers(0, 10**9))
    delays = {t: (0 if t == "d" else 160 * int(t)) for t in CAMERA_TOKENS}
    k_rec = 5  # first exposure of the recording (before the start drops)
    total = before + n_lit + after
    # t0 somewhere in the period before exposure (k_rec + before) of the head camera
    k_on = k_rec + before
    phase = int(rng.integers(2000, PERIOD_US - 2000)) if t0_phase_us is None else int(t0_phase_us)
    t0 = origin + (k_on - 1) * PERIOD_US + phase
    t1 = origin + (k_on + n_lit - 1) * PERIOD_US + int(rng.integers(2000, PERIOD_US - 2000))
    depth = Intrinsics(static_hw[1] * 0.79, static_hw[1] * 0.79, static_hw[1] / 2 - 0.5, static_hw[0] / 2 - 0.5,
                       static_hw[1], static_hw[0], np.array([0.03, -0.01, 0, 0, 0, 0, 0, 0]))
    ego_poses = ego_path(total, rng)
    cameras, truth, offsets = {}, {}, {}
    for t in CAMERA_TOKENS:
        calib = ego_calibration() if t == "d" else static_calibration(t, depth, rng)
        n_start = (start_drops or {}).get(t, int(rng.integers(1, 4)))
        ks = np.arange(k_rec + n_start, k_rec + total)
        exp_os = origin + ks * PERIOD_US + delays[t]
        lit_k = (exp_os >= t0) & (exp_os < t1)
        keep = np.ones(len(ks), bool)
        drops = rng.random(len(ks)) < drop_rate
        if keep_transitions:
            sw = np.nonzero(np.diff(lit_k.astype(int)) != 0)[0]
            for s in sw:
                drops[max(s - 1, 0):s + 3] = False
        keep &= ~drops
        for off in (extra_drops or {}).get(t, []):
            keep[ks == k_rec + off] = False
        keep[0] = keep[-1] = True
        ks = ks[keep]
        exp_os = exp_os[keep]
        lit_k = lit_k[keep]
        if lit_in is not None and not lit_in.get(t, True):
            lit_k[:] = False
        offsets[t] = int(rng.integers(-5 * 10**15, 5 * 10**15))
        ticks = exp_os + offsets[t] + rng.integers(-40, 41, len(exp_os))
        intr = calib.depth
        if t == "d":
            poses = [ego_poses[k - k_rec] for k in ks]
        else:
            R_d, T_d = matrix_to_rt(calib.world_to_depth())
            poses = [(R_d, T_d)] * len(ks)
        ir = np.zeros((len(ks), intr.height, intr.width), np.uint16)
        for i, (R_d, T_d) in enumerate(poses):
            hidden = rng.random(len(layout)) < hidden_rate
            ir[i], _ = render_ir(intr, R_d, T_d, layout, rng, bool(lit_k[i]), hidden, 0, scene)
        cameras[t] = CameraStream(t, ticks.astype(np.int64), ir, calib, delays[t])
        truth[t] = ks.astype(np.int64)
    # pad: 120 Hz on its own phase, from before the first exposure to after the last
    pad_t0 = origin + k_rec * PERIOD_US - 20000 + rng.uniform(0, PAD_PERIOD_US)
    M = int((total * PERIOD_US + 40000) / PAD_PERIOD_US)
    applied = pad_t0 + np.arange(M) * PAD_PERIOD_US
    os_ts = np.rint(applied + PAD_SENSOR_DELAY_US).astype(np.int64)
    force = np.zeros((M, GRID_ROWS, GRID_COLS), np.float32)
    force[:, 40:50, 60:80] = (10.0 + np.arange(M, dtype=np.float32))[:, None, None]  # frame id in a patch
    force[:, 0:3, 0:3] = 1.0  # below the 0.5 kPa noise floor (1 count ~ 0.37 kPa)
    pad = PadStream(os_ts, force, PAD_SENSOR_DELAY_US)
    return SyncSession(cameras, pad, MarkerLog(int(t0), int(t1), int(origin), PERIOD_US), layout, delays, truth,
                       applied, offsets)


def true_pad_frame(session: SyncSession, pulse_os_us: np.ndarray) -> np.ndarray:
    """The pad frame whose pressure was applied nearest to each pulse."""
    a = session.pad_applied_us
    return np.argmin(np.abs(a[None, :] - np.asarray(pulse_os_us, dtype=np.float64)[:, None]), axis=1)
