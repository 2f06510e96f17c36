"""Training views for the built-in init models, rendered by the rig simulator.

Each sample is one static-camera view of a random participant's hand in a
random gesture frame, rendered with the simulator's own image formation
(`egopressure.synth.imaging.render_color`: the planar scene with its pad
texture, green surround and marker frame, the hand with the forearm sleeve,
shadows, blur, sensor noise, JPEG) - never with the differentiable renderer.

Only a square *window* of the camera image around the hand is rendered: a
window of a distorted camera is the same camera with its principal point
shifted (OpenCV distortion acts on normalised coordinates), so the window's
pixels are exactly those of the full image, at a fraction of the cost. The
window is then JPEG-compressed at the rig's quality, like a recorded frame.

What varies (`TrainingSpec`): participants (betas, skin tone, sampled from a
seed stream disjoint from any simulated session's), hand side, gesture and
time within it (the simulator's gesture library and trajectories), camera
placement (azimuth all round, elevation 25-75 deg, 0.38-0.68 m from the
pad), intrinsics and distortion, pad texture (the four overlays with
procedural seeds `scene_seeds`), lighting of the markers.

A sample (`TrainingView`) keeps the window image and, in window pixels, the
true hand mask, the 21 keypoints and the hand box, plus the MANO parameters
in the camera frame, so that the trainer can crop with augmentation exactly as
the stage crops recorded frames (`egopressure.init.crops`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from egopressure.configbase import ConfigBase
from egopressure.rig.camera import Intrinsics

_CACHE: dict = {}


class TrainingSpec(ConfigBase):
    """What the training views are drawn from (part of the models' manifest)."""

    n_views: int = 2148
    """Number of rendered views."""
    seed: int = 0
    """Seed of every draw (views are a pure function of (seed, index))."""
    participant_stream: int = 7919
    """Offset of the participant seed stream (disjoint from simulated sessions')."""
    scene_seeds: tuple[int, ...] = (101, 202, 303, 404, 505, 606)
    """Procedural seeds of the pad overlays / cloth used in training (sessions use their SimConfig seed)."""
    textures: tuple[str, ...] = ("white", "green", "dark_wood", "light_wood")
    """Pad overlays."""
    left_fraction: float = 0.3
    """Fraction of left hands."""
    color_scale: tuple[float, float] = (0.21, 0.31)
    """Range of the colour image scale relative to the real rig (the demo uses 0.25)."""
    elevation_deg: tuple[float, float] = (25.0, 75.0)
    distance_m: tuple[float, float] = (0.38, 0.68)
    window_scale: float = 1.7
    """Rendered window side / the hand box's longer side."""
    jpeg_quality: tuple[int, int] = (80, 95)


@dataclass
class TrainingView:
    """One rendered window (pixels of the window: u right, v down).

    - `image` (S, S, 3) uint8 BGR, after JPEG;
    - `mask` (S, S) bool: the hand (not the sleeve), front-most;
    - `keypoints_2d` (21, 2) float32 window pixels (distorted, as the image);
    - `box` (4,) float32 x0, y0, x1, y1 of the mask, window pixels;
    - `side`: "right" / "left";
    - `global_orient` (3,), `hand_pose` (45,) rad axis-angle in the CAMERA frame
      (flat-hand convention); `betas` (10,); `transl` (3,) m camera frame (so
      camera-frame vertices = LBS(betas, pose) + transl);
    - `keypoints_cam` (21, 3) m camera frame; `fx`, `cx`, `cy` window intrinsics.
    """

    image: np.ndarray
    mask: np.ndarray
    keypoints_2d: np.ndarray
    box: np.ndarray
    side: str
    global_orient: np.ndarray
    hand_pose: np.ndarray
    betas: np.ndarray
    transl: np.ndarray
    keypoints_cam: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float


def _hand_tools(side: str):
    key = ("hand", side)
    if key not in _CACHE:
        from egopressure.hand.synthetic import synthetic_hand
        from egopressure.synth.appearance import SleeveBuilder

        model = synthetic_hand(side)
        _CACHE[key] = (model, SleeveBuilder(model))
    return _CACHE[key]


def _scene(texture: str, seed: int):
    key = ("scene", texture, seed)
    if key not in _CACHE:
        from egopressure.synth.scene import PlanarScene

        _CACHE[key] = PlanarScene(texture, seed)
    return _CACHE[key]


def _random_camera(rng: np.random.Generator, spec: TrainingSpec) -> tuple[Intrinsics, np.ndarray, np.ndarray]:
    """A static camera like the synthetic rig's, anywhere on the upper hemisphere:
    (full-image intrinsics, R, T) world -> colour."""
    from egopressure.synth.rig import (REAL_COLOR_HFOV_DEG, REAL_STATIC_COLOR_SIZE, WORKSPACE_CENTRE,
                                       StaticCameraPlacement, _intrinsics, static_camera_pose)

    W, H = REAL_STATIC_COLOR_SIZE
    f = (W / 2) / np.tan(np.deg2rad(REAL_COLOR_HFOV_DEG / 2))
    intr = _intrinsics(W, H, f, rng, float(rng.uniform(0.0, 1.6)), (-0.07, -0.03)).scaled(
        float(rng.uniform(*spec.color_scale)))
    place = StaticCameraPlacement(float(rng.uniform(-180, 180)), float(rng.uniform(*spec.elevation_deg)),
                                  float(rng.uniform(*spec.distance_m)))
    target = WORKSPACE_CENTRE + rng.uniform(-0.03, 0.03, 3)
    R, T = static_camera_pose(place, target)
    return intr, R, T


def fast_sensor(intr: Intrinsics, step: int = 8):
    """A `egopressure.synth.rig.SensorModel` of a (window) camera whose sampling
    map is undistorted on a coarse grid (every `step` pixels) and interpolated
    bilinearly: the distortion field is smooth, so the error is far below a
    pixel, at a fraction of the full per-pixel Newton solve."""
    from egopressure.synth.rig import SensorModel, _undistort_pixels

    H, W = intr.height, intr.width
    gu = np.arange(0, W + step, step, dtype=np.float64)
    gv = np.arange(0, H + step, step, dtype=np.float64)
    uu, vv = np.meshgrid(gu, gv)
    ideal_c = _undistort_pixels(np.stack([uu, vv], -1).reshape(-1, 2), intr).reshape(len(gv), len(gu), 2)
    # Bilinear interpolation of the coarse map at every pixel centre.
    u = np.arange(W, dtype=np.float64) / step
    v = np.arange(H, dtype=np.float64) / step
    i0, j0 = np.floor(v).astype(int), np.floor(u).astype(int)
    fv, fu = (v - i0)[:, None, None], (u - j0)[None, :, None]
    i1, j1 = np.minimum(i0 + 1, len(gv) - 1), np.minimum(j0 + 1, len(gu) - 1)
    a = ideal_c[i0][:, j0] * (1 - fu) + ideal_c[i0][:, j1] * fu
    b = ideal_c[i1][:, j0] * (1 - fu) + ideal_c[i1][:, j1] * fu
    ideal = a * (1 - fv) + b * fv
    rays = np.stack([(ideal[..., 0] - intr.cx) / intr.fx, (ideal[..., 1] - intr.cy) / intr.fy,
                     np.ones((H, W))], axis=-1)
    return SensorModel(intr, ideal, rays)


def _participant(spec: TrainingSpec, pid: int, side: str):
    key = ("participant", spec.participant_stream, spec.seed, pid, side)
    if key not in _CACHE:
        from egopressure.synth.appearance import skin_appearance
        from egopressure.synth.contact import HandRig
        from egopressure.synth.motion import sample_participant

        model, _ = _hand_tools(side)
        part = sample_participant(pid, np.random.default_rng([spec.participant_stream, int(spec.seed), pid]))
        app = skin_appearance(model, part.skin_rgb, np.random.default_rng([spec.participant_stream, pid, 1]))
        if len(_CACHE) > 2000:
            _CACHE.clear()
        _CACHE[key] = (part, HandRig(model, part.betas), app)
    return _CACHE[key]


def render_training_group(spec: TrainingSpec, index: int, n_cameras: int = 3,
                          n_participants: int = 400) -> list[TrainingView]:
    """Render group `index` of `spec`: one random hand pose (participant drawn
    from a pool of `n_participants`), seen by `n_cameras` random cameras.
    Views whose hand leaves the image or is tiny are skipped."""
    from scipy.spatial.transform import Rotation

    from egopressure.rig.camera import project_points
    from egopressure.rig.markers import default_marker_layout
    from egopressure.synth.contact import deform_on_pad, place_hand
    from egopressure.synth.frames import FrameJob, mesh_layer
    from egopressure.synth.imaging import MarkerState, NoiseParams, hand_shadow_maps, render_color, scene_background
    from egopressure.synth.motion import GESTURES, build_trajectory

    rng = np.random.default_rng([int(spec.seed), 0x1A17, int(index)])
    side = "left" if rng.random() < spec.left_fraction else "right"
    model, sleeve = _hand_tools(side)
    part, rig, app = _participant(spec, int(rng.integers(0, n_participants)), side)
    names = sorted(GESTURES)
    g = GESTURES[names[int(rng.integers(0, len(names)))]]
    duration = 2.0
    traj = build_trajectory(g, side, duration, 1, rng, pose_noise=float(rng.uniform(0.3, 1.2)))
    sample = traj.sample(np.array([rng.uniform(0.0, duration)]))
    hand = place_hand(rig, sample, g.anchor)
    verts = hand.vertices[0]
    disp = deform_on_pad(verts, hand.normals[0])
    deformed = verts + disp[:, None] * hand.normals[0]
    sv, sf = sleeve.build(deformed)
    job = FrameJob(0, 0, "", deformed, np.asarray(model.faces), app.albedo, app.ir_albedo, sv, sf, np.eye(4),
                   False, ("1",))
    mesh = mesh_layer(job)
    shadows = hand_shadow_maps(mesh.verts, mesh.faces)
    texture = spec.textures[int(rng.integers(0, len(spec.textures)))]
    scene = _scene(texture, spec.scene_seeds[int(rng.integers(0, len(spec.scene_seeds)))])
    markers = default_marker_layout().positions
    ms = MarkerState(markers, np.full(len(markers), bool(rng.random() < 0.5)))
    kp = hand.keypoints[0]
    j0 = model.rest_joints(part.betas)[0]
    go_w = Rotation.from_rotvec(hand.full_pose[0, :3])
    out = []
    for _ in range(n_cameras):
        intr, R, T = _random_camera(rng, spec)
        pc = deformed @ R.T + T
        if pc[:, 2].min() < 0.1:
            continue
        uv = project_points(deformed, R, T, intr)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        if lo[0] < 2 or lo[1] < 2 or hi[0] > intr.width - 3 or hi[1] > intr.height - 3:
            continue
        b = float(max(hi - lo))
        if b < 24:
            continue
        S = int(np.ceil(b * spec.window_scale))
        c = (lo + hi) / 2 + rng.uniform(-0.08, 0.08, 2) * b
        x0, y0 = int(np.floor(c[0] - S / 2)), int(np.floor(c[1] - S / 2))
        win = Intrinsics(intr.fx, intr.fy, intr.cx - x0, intr.cy - y0, S, S, intr.dist)
        sensor = fast_sensor(win)
        bg = scene_background(scene, sensor, R, T)
        noise = NoiseParams(color_noise=float(rng.uniform(0.5, 1.5)), blur_sigma_px=float(rng.uniform(0.4, 0.8)))
        rgb, mask = render_color(sensor, R, T, bg, mesh, shadows, ms, rng, noise)
        if not mask.any():
            continue
        q = int(rng.integers(spec.jpeg_quality[0], spec.jpeg_quality[1] + 1))
        _, buf = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, q])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        ys, xs = np.nonzero(mask)
        box = np.array([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5], np.float32)
        # Camera-frame MANO parameters: LBS rotates about the wrist joint j0, so
        # R_c (R_w (v - j0) + j0 + t) + T = (R_c R_w)(v - j0) + j0 + [R_c (j0 + t) + T - j0].
        go_c = (Rotation.from_matrix(R) * go_w).as_rotvec()
        transl_c = R @ (j0 + hand.transl[0]) + T - j0
        out.append(TrainingView(
            image=img, mask=mask, keypoints_2d=project_points(kp, R, T, win).astype(np.float32), box=box,
            side=side, global_orient=go_c.astype(np.float32), hand_pose=hand.full_pose[0, 3:].astype(np.float32),
            betas=np.asarray(part.betas, np.float32), transl=transl_c.astype(np.float32),
            keypoints_cam=(kp @ R.T + T).astype(np.float32), fx=float(win.fx), fy=float(win.fy),
            cx=float(win.cx), cy=float(win.cy)))
    return out


def _render_groups(args) -> list[TrainingView]:
    spec_json, indices = args
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    spec = TrainingSpec.model_validate_json(spec_json)
    out = []
    for i in indices:
        out.extend(render_training_group(spec, i))
    return out


def n_groups_for(n_views: int) -> int:
    """Groups to render for `n_views` views (3 cameras a group, some skipped)."""
    return int(np.ceil(n_views / 3 * 1.15)) + 8


def generate_training_views(spec: TrainingSpec, workers: int = 2, progress=None, cache_dir=None,
                            shard_groups: int = 48) -> list[TrainingView]:
    """Render `spec.n_views` views: groups of 3 cameras per hand pose, in group
    order, a pure function of `spec` whatever `workers`. With `cache_dir`,
    shards of `shard_groups` groups are saved there as they finish and reused
    by a later call with the same spec (an interrupted build resumes)."""
    import multiprocessing as mp
    from pathlib import Path

    n_groups = n_groups_for(spec.n_views)
    shards = [list(range(a, min(a + shard_groups, n_groups))) for a in range(0, n_groups, shard_groups)]
    tag = spec.model_copy(update={"n_views": 0}).content_hash()[:12]  # shards do not depend on n_views
    cache = Path(cache_dir) if cache_dir is not None else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    views: list[TrainingView] = []

    def path_of(k):
        return cache / f"views-{tag}-{k:04d}.npz" if cache is not None else None

    todo = []
    results: dict[int, list[TrainingView]] = {}
    for k, _ in enumerate(shards):
        p = path_of(k)
        if p is not None and p.is_file():
            results[k] = load_views(p)
        else:
            todo.append(k)
    pool = mp.get_context("spawn").Pool(workers) if workers > 1 and todo else None
    try:
        for k in range(len(shards)):
            if k not in results:
                chunks = [(spec.model_dump_json(), shards[k][i:i + 4]) for i in range(0, len(shards[k]), 4)]
                parts = pool.map(_render_groups, chunks) if pool is not None else [_render_groups(c) for c in chunks]
                results[k] = [v for part in parts for v in part]
                if path_of(k) is not None:
                    save_views(path_of(k), results[k])
            views.extend(results.pop(k))
            if progress is not None:
                progress.advance("training views", min(len(views), spec.n_views), spec.n_views)
            if len(views) >= spec.n_views:
                break
    finally:
        if pool is not None:
            pool.terminate()
    if len(views) < spec.n_views:
        raise RuntimeError(f"training views: rendered {len(views)} < {spec.n_views}")
    return views[:spec.n_views]


def save_views(path, views: list[TrainingView]) -> None:
    """Pack views into one .npz (images and masks flattened with offsets)."""
    sizes = np.array([v.image.shape[0] for v in views], np.int64)
    off = np.concatenate([[0], np.cumsum(sizes * sizes)])
    np.savez(path, sizes=sizes, offsets=off,
             images=np.concatenate([v.image.reshape(-1, 3) for v in views]),
             masks=np.concatenate([v.mask.reshape(-1) for v in views]),
             **{k: np.stack([np.asarray(getattr(v, k), np.float32) for v in views])
                for k in ("keypoints_2d", "box", "global_orient", "hand_pose", "betas", "transl", "keypoints_cam",
                          "fx", "fy", "cx", "cy")},
             left=np.array([v.side == "left" for v in views]))


def load_views(path) -> list[TrainingView]:
    """Inverse of `save_views`."""
    with np.load(path) as f:
        z = {k: f[k] for k in f.files}  # each npz access decompresses: read every array once
    out = []
    for i, s in enumerate(z["sizes"]):
        a, b = z["offsets"][i], z["offsets"][i + 1]
        out.append(TrainingView(
            image=z["images"][a:b].reshape(s, s, 3).copy(), mask=z["masks"][a:b].reshape(s, s).copy(),
            keypoints_2d=z["keypoints_2d"][i], box=z["box"][i], side="left" if z["left"][i] else "right",
            global_orient=z["global_orient"][i], hand_pose=z["hand_pose"][i], betas=z["betas"][i],
            transl=z["transl"][i], keypoints_cam=z["keypoints_cam"][i], fx=float(z["fx"][i]), fy=float(z["fy"][i]),
            cx=float(z["cx"][i]), cy=float(z["cy"][i])))
    return out
