"""Motion of the simulated participant: the gesture library, keyframed hand
trajectories, hand shapes and skin tones, and the head-mounted camera's motion.

Gestures (paper, supplementary "Details about Gesture Description") are
written for the right hand in the world frame (participant at +y, looking
toward -y; world x to the participant's right; the hand palm-down with the
fingers pointing away from the participant, -y). A repetition is a list of
phase keys in normalised time; each key fixes

- the articulation, as anatomical angles (15, 3) deg of
  `egopressure.hand.poses` (a named pose or a variant of one);
- the hand's orientation relative to palm-down: yaw (about world z, positive
  turns the fingers toward +x: clockwise seen from above), pitch (positive
  lowers the fingertips) and roll (positive raises the thumb side);
- the target of the gesture's *anchor* point (e.g. the index fingertip) on the
  pad, world xy metres;
- the press depth, metres: > 0 is the depth by which the lowest point of the
  hand over the device reaches below the pad surface (the soft tissue's
  penetration of the undeformed mesh), < 0 a hover height above it.

Repetitions get per-repetition perturbations (anchor position, orientation,
depth, timing, articulation noise). Channels are interpolated with monotone
cubic (PCHIP) curves, so the press depth never overshoots its keys; the
articulation is interpolated in anatomical angles and converted with
`poses.angles_to_articulation`. The left hand is the exact mirror image (world
x -> -x; `mirror_axis_angle` for rotations), except that the rotate-left /
rotate-right gestures keep their sense of rotation.

`HandTrajectory.sample(times)` returns the keyframed channels at any times;
the hand's translation is solved from the contact constraint by
`egopressure.synth.contact.place_hand`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial.transform import Rotation

from egopressure.hand import poses as hand_poses
from egopressure.hand.model import mirror_axis_angle
from egopressure.synth.rig import upright_look_at

LOW_DEPTH_M = (0.0015, 0.0025)
"""Range of the press depth of low-force gestures, metres."""
HIGH_DEPTH_M = (0.004, 0.006)
"""Range of the press depth of high-force gestures, metres."""
NO_CONTACT_HOVER_M = (0.006, 0.015)
"""Range of the closest approach of no-contact gestures (hover height), metres."""
HOVER_M = 0.045
"""Hover height between repetitions, metres."""


# -- keyframes ------------------------------------------------------------------


@dataclass(frozen=True)
class Key:
    """One phase key of a gesture repetition (see the module docstring).

    `u` is the normalised time in the repetition [0, 1]; `pose` a named pose
    or (15, 3) anatomical angles (deg); `depth` is "press", "hover", "near"
    (the no-contact approach) or a number (metres, > 0 into the pad)."""

    u: float
    pose: str | np.ndarray
    depth: str | float = "hover"
    xy: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0


@dataclass(frozen=True)
class GestureSpec:
    """A gesture of the library.

    - `name`: as in sequence names (`index_press_high`);
    - `family`: the paper's gesture family (`index press`, ...);
    - `anchor`: which hand point is placed at the key's xy (`ANCHORS`);
    - `base_xy`: where on the pad the gesture happens, world metres;
    - `force`: "low", "high", "none" (no contact) or "calibration";
    - `keys`: one repetition's phase keys;
    - `paper_repetitions`: 5 for single-touch gestures, 3 for sequential ones;
    - `keep_rotation_sense`: the left hand rotates the same way (rotate left/right).
    """

    name: str
    family: str
    anchor: str
    base_xy: tuple[float, float]
    force: str
    keys: tuple[Key, ...]
    paper_repetitions: int = 5
    keep_rotation_sense: bool = False

    @property
    def has_contact(self) -> bool:
        return self.force in ("low", "high")


ANCHORS: dict[str, tuple[int, ...]] = {
    "index_tip": (8,),
    "palm": (0, 5, 9, 13, 17, 9, 9),
    "middle_mcp": (9,),
    "fingertips": (8, 12, 16, 20),
    "thumb_index": (4, 8),
    "knuckles": (5, 9, 13, 17),
}
"""Anchor points as the mean of 21-keypoint indices (release order)."""


def _angles(name: str) -> np.ndarray:
    return np.array(hand_poses.NAMED_POSE_ANGLES[name], dtype=np.float64)


def _blend(a: str | np.ndarray, b: str | np.ndarray, w: float) -> np.ndarray:
    aa = _angles(a) if isinstance(a, str) else a
    bb = _angles(b) if isinstance(b, str) else b
    return (1 - w) * aa + w * bb


THUMB_CLEAR_CMC_DEG = (-20.0, -10.0, -15.0)
"""Thumb CMC (flexion, abduction, twist) that lifts the thumb out of the palm
plane, so a palm-down hand touches with the palm or the fingers, not the thumb."""
THUMB_DOWN_DEG = ((20.0, 30.0, 0.0), (25.0, 0.0, 0.0), (20.0, 0.0, 0.0))
"""Thumb CMC, MCP, IP angles of a thumb hooked down (palmar), for grasp edge thumb-down."""


def _with_thumb(pose: str | np.ndarray, cmc=THUMB_CLEAR_CMC_DEG, mcp=None, ip=None) -> np.ndarray:
    """`pose` with the thumb's joints replaced (degrees, (flexion, abduction, twist))."""
    from egopressure.hand import anatomy

    ang = (_angles(pose) if isinstance(pose, str) else np.asarray(pose, dtype=np.float64)).copy()
    j = anatomy.DIGIT_JOINTS["thumb"]
    for jj, val in zip(j, (cmc, mcp, ip)):
        if val is not None:
            ang[jj - 1] = val
    return hand_poses.clip_to_joint_limits(ang)


def _mix(fingers_from: str, others_from: str, fingers=("index",), thumb_from: str | None = None) -> np.ndarray:
    """Digits `fingers` (and the thumb) from one named pose, the other fingers from another."""
    from egopressure.hand import anatomy

    ang = _angles(others_from).copy()
    src = _angles(fingers_from)
    for name in fingers:
        for jj in anatomy.DIGIT_JOINTS[name]:
            ang[jj - 1] = src[jj - 1]
    if thumb_from is not None:
        t = _angles(thumb_from)
        for jj in anatomy.DIGIT_JOINTS["thumb"]:
            ang[jj - 1] = t[jj - 1]
    return ang


def _one_finger(base: str | np.ndarray, finger: str, extra_flexion_deg: float, others_deg: float = -3.0) -> np.ndarray:
    """`base` pose with one finger flexed more at its MCP (it presses) and the others lifted."""
    ang = (_angles(base) if isinstance(base, str) else np.asarray(base, dtype=np.float64)).copy()
    from egopressure.hand import anatomy

    for name in ("index", "middle", "ring", "pinky"):
        j = anatomy.DIGIT_JOINTS[name][0] - 1
        ang[j, 0] += extra_flexion_deg if name == finger else others_deg
    return hand_poses.clip_to_joint_limits(ang)


def _press_keys(pose, pitch: float, roll: float = 0.0, drag: tuple[float, float] = (0.0, 0.0),
                yaw_turn: float = 0.0, pose_end=None) -> tuple[Key, ...]:
    """Approach, press (and optionally drag / rotate / change pose), release."""
    pe = pose if pose_end is None else pose_end
    dx, dy = drag
    return (
        Key(0.0, pose, "hover", (0.0, 0.0), 0.0, pitch, roll),
        Key(0.28, pose, 0.0, (0.0, 0.0), 0.0, pitch, roll),
        Key(0.40, pose, "press", (0.0, 0.0), 0.0, pitch, roll),
        Key(0.66, pe, "press", (dx, dy), yaw_turn, pitch, roll),
        Key(0.78, pe, 0.0, (dx, dy), yaw_turn, pitch, roll),
        Key(1.0, pe, "hover", (dx, dy), yaw_turn, pitch, roll),
    )


def _onebyone_keys(base: np.ndarray, pitch: float, extra: float) -> tuple[Key, ...]:
    keys = [Key(0.0, base, "hover", pitch=pitch)]
    fingers = ("index", "middle", "ring", "pinky")
    for i, f in enumerate(fingers):
        u0 = 0.05 + 0.9 * i / len(fingers)
        du = 0.9 / len(fingers)
        pose = _one_finger(base, f, extra)
        keys += [Key(u0 + 0.15 * du, pose, "near", pitch=pitch), Key(u0 + 0.40 * du, pose, "press", pitch=pitch),
                 Key(u0 + 0.60 * du, pose, "press", pitch=pitch), Key(u0 + 0.85 * du, pose, "near", pitch=pitch)]
    keys.append(Key(1.0, base, "hover", pitch=pitch))
    return tuple(keys)


def _calibration_keys() -> tuple[Key, ...]:
    """Spread fingers, the hand turning slowly above the pad (no contact)."""
    s = "spread"
    return (
        Key(0.00, s, -0.075, (0.0, 0.0), 0.0, 0.0, 0.0),
        Key(0.20, s, -0.080, (0.01, 0.0), 15.0, 10.0, 60.0),
        Key(0.40, s, -0.085, (0.0, -0.01), -10.0, 0.0, 150.0),
        Key(0.60, s, -0.080, (-0.01, 0.0), -25.0, -10.0, 80.0),
        Key(0.80, s, -0.075, (0.0, 0.01), 10.0, 5.0, -40.0),
        Key(1.00, s, -0.075, (0.0, 0.0), 0.0, 0.0, 0.0),
    )


def _gesture_library() -> dict[str, GestureSpec]:
    lib: dict[str, GestureSpec] = {}

    def add(spec: GestureSpec) -> None:
        lib[spec.name] = spec

    palm = _with_thumb("palm_press")
    flat = _with_thumb("flat")
    cupped = _with_thumb("cupped")
    index = _angles("index_point")
    fingers = _with_thumb("fingers_press")
    pinch_open = _mix("relaxed", "fist", fingers=("index",), thumb_from="relaxed")
    pinch_closed = _mix("pinch", "fist", fingers=("index",), thumb_from="pinch")
    add(GestureSpec("calibration_routine", "calibration routine", "palm", (0.0, 0.015), "calibration",
                    _calibration_keys(), paper_repetitions=1))
    forces = (("high", "high"), ("low", "low"), ("no_contact", "none"))
    for suffix, force in forces:
        add(GestureSpec(f"index_press_{suffix}", "index press", "index_tip", (0.02, -0.005), force,
                        _press_keys(index, pitch=38.0)))
        add(GestureSpec(f"pinch_thumb_down_{suffix}", "pinch thumb-down", "thumb_index", (0.0, 0.0), force,
                        _press_keys(pinch_open, pitch=10.0, roll=8.0, pose_end=pinch_closed)))
        add(GestureSpec(f"press_palm_{suffix}", "press palm", "palm", (0.0, -0.012), force,
                        _press_keys(palm, pitch=-4.0)))
        add(GestureSpec(f"press_palm_and_fingers_{suffix}", "press palm-and-fingers", "middle_mcp", (0.0, -0.005),
                        force, _press_keys(flat, pitch=2.5)))
        add(GestureSpec(f"press_fingers_{suffix}", "press fingers", "fingertips", (0.0, -0.01), force,
                        _press_keys(fingers, pitch=14.0)))
    for suffix, force in forces[:2]:
        add(GestureSpec(f"press_flat_onebyone_{suffix}", "press flat one-by-one", "knuckles", (0.0, 0.0), force,
                        _onebyone_keys(flat, pitch=6.0, extra=10.0), paper_repetitions=3))
        add(GestureSpec(f"press_cupped_onebyone_{suffix}", "press cupped one-by-one", "knuckles", (0.0, 0.0), force,
                        _onebyone_keys(cupped, pitch=4.0, extra=14.0), paper_repetitions=3))
    add(GestureSpec("index_press_pull", "index press", "index_tip", (0.02, -0.03), "low",
                    _press_keys(index, pitch=38.0, drag=(0.0, 0.045))))
    add(GestureSpec("index_press_push", "index press", "index_tip", (0.02, 0.02), "low",
                    _press_keys(index, pitch=38.0, drag=(0.0, -0.045))))
    add(GestureSpec("index_press_rotate_left", "index press", "index_tip", (0.02, -0.005), "low",
                    _press_keys(index, pitch=38.0, yaw_turn=-35.0), keep_rotation_sense=True))
    add(GestureSpec("index_press_rotate_right", "index press", "index_tip", (0.02, -0.005), "low",
                    _press_keys(index, pitch=38.0, yaw_turn=35.0), keep_rotation_sense=True))
    add(GestureSpec("pull_towards", "pull towards", "fingertips", (0.0, -0.035), "low",
                    _press_keys(fingers, pitch=14.0, drag=(0.0, 0.05))))
    add(GestureSpec("push_away", "push away", "fingertips", (0.0, 0.02), "low",
                    _press_keys(fingers, pitch=14.0, drag=(0.0, -0.05))))
    add(GestureSpec("pinch_zoom", "pinch zoom", "thumb_index", (0.0, 0.0), "low",
                    _press_keys(pinch_closed, pitch=10.0, roll=8.0, pose_end=pinch_open)))
    # Grasp edge: fingers on the pad along its near edge (the participant's side), the thumb hooked
    # down in front of the rig (thumb-down) or resting up (thumb-up).
    thumb_down = dict(zip(("cmc", "mcp", "ip"), THUMB_DOWN_DEG))
    grasp = {
        "curled_thumb_down": (_with_thumb("grasp_edge_curled_thumb_down", **thumb_down), 50.0),
        "curled_thumb_up": (_with_thumb("grasp_edge_curled_thumb_up"), 20.0),
        "uncurled_thumb_down": (_with_thumb("grasp_edge_uncurled_thumb_down", **thumb_down), 8.0),
    }
    for variant, (pose, pitch) in grasp.items():
        add(GestureSpec(f"grasp_edge_{variant}", "grasp edge", "fingertips", (0.0, 0.058), "low",
                        _press_keys(pose, pitch=pitch)))
    return lib


GESTURES: dict[str, GestureSpec] = _gesture_library()
"""The gesture library, by name."""


def gesture(name: str) -> GestureSpec:
    """The library entry of gesture `name`; KeyError naming the known ones."""
    try:
        return GESTURES[name]
    except KeyError:
        raise KeyError(f"unknown gesture {name!r}; known: {', '.join(sorted(GESTURES))}") from None


# -- trajectories ----------------------------------------------------------------


def base_orientation(side: str) -> np.ndarray:
    """(3, 3) canonical -> world rotation of the hand lying palm-down, fingers
    toward -y (away from the participant), thumb toward the body's midline."""
    # Canonical: fingers -x, dorsal +y, radial (thumb) +z; right hand thumb -> world -x.
    R = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    if side == "left":
        M = np.diag([-1.0, 1.0, 1.0])
        R = M @ R @ M
    return R


def local_rotation(yaw_deg, pitch_deg, roll_deg) -> Rotation:
    """World-frame rotation applied to the palm-down hand (right-hand convention)."""
    yaw, pitch, roll = (np.asarray(a, dtype=np.float64) for a in (yaw_deg, pitch_deg, roll_deg))
    rz = Rotation.from_rotvec(np.stack([0 * yaw, 0 * yaw, np.deg2rad(yaw)], axis=-1))
    ry = Rotation.from_rotvec(np.stack([0 * roll, -np.deg2rad(roll), 0 * roll], axis=-1))
    rx = Rotation.from_rotvec(np.stack([-np.deg2rad(pitch), 0 * pitch, 0 * pitch], axis=-1))
    return rz * ry * rx


@dataclass(frozen=True)
class TrajectorySample:
    """Keyframed channels at T times.

    - `global_orient` (T, 3) rad axis-angle (canonical -> world, about the wrist joint);
    - `articulation` (T, 45) rad, flat-hand convention, for the hand's side;
    - `anchor_xy` (T, 2) world metres; `depth` (T,) metres (> 0 into the pad);
    """

    global_orient: np.ndarray
    articulation: np.ndarray
    anchor_xy: np.ndarray
    depth: np.ndarray

    @property
    def full_pose_without_transl(self) -> np.ndarray:
        """(T, 48) rad: global orientation then articulation."""
        return np.concatenate([self.global_orient, self.articulation], axis=1)


@dataclass(frozen=True)
class HandTrajectory:
    """A keyframed hand trajectory over one sequence (times in seconds from
    the first trigger pulse). `anchor` names the `ANCHORS` entry."""

    side: str
    anchor: str
    key_times: np.ndarray
    angles: np.ndarray
    """(N, 15, 3) deg anatomical angles per key (right-hand convention)."""
    yaw_pitch_roll: np.ndarray
    """(N, 3) deg per key (right-hand convention)."""
    anchor_xy: np.ndarray
    """(N, 2) world metres per key (right-hand world)."""
    depth: np.ndarray
    """(N,) metres per key."""
    keep_rotation_sense: bool = False

    def sample(self, times: np.ndarray) -> TrajectorySample:
        t = np.clip(np.asarray(times, dtype=np.float64), self.key_times[0], self.key_times[-1])

        def interp(values):
            return PchipInterpolator(self.key_times, values, axis=0, extrapolate=True)(t)

        ang = interp(self.angles.reshape(len(self.key_times), -1)).reshape(len(t), 15, 3)
        art = hand_poses.angles_to_articulation(ang)
        ypr = interp(self.yaw_pitch_roll)
        xy = interp(self.anchor_xy)
        depth = interp(self.depth)
        if self.side == "left":
            if self.keep_rotation_sense:
                ypr = ypr * np.array([-1.0, 1.0, 1.0])  # mirrored below back to the same sense
            xy = xy * np.array([-1.0, 1.0])
        rot = local_rotation(ypr[:, 0], ypr[:, 1], ypr[:, 2])
        R = rot.as_matrix() @ base_orientation("right")
        go = Rotation.from_matrix(R).as_rotvec()
        if self.side == "left":
            go = mirror_axis_angle(go)
            art = mirror_axis_angle(art)
        return TrajectorySample(go, art, xy, depth)


def _force_depth(force: str, rng: np.random.Generator) -> tuple[float, float]:
    """(press depth, near depth) of one repetition, metres."""
    near = -rng.uniform(*NO_CONTACT_HOVER_M)
    if force == "low":
        return rng.uniform(*LOW_DEPTH_M), near
    if force == "high":
        return rng.uniform(*HIGH_DEPTH_M), near
    return near, near


def build_trajectory(spec: GestureSpec, side: str, duration_s: float, repetitions: int,
                     rng: np.random.Generator, pose_noise: float = 0.4, start_s: float = 0.12,
                     end_margin_s: float = 0.10) -> HandTrajectory:
    """Keyframes of `repetitions` repetitions of `spec` over [0, duration_s]
    (the hand hovers before and after), with per-repetition perturbations.

    `pose_noise` scales `poses.NOISE_STD_DEG` for the articulation noise."""
    if repetitions < 1:
        raise ValueError(f"repetitions must be >= 1, got {repetitions}")
    span = duration_s - start_s - end_margin_s
    if span <= 0.2:
        raise ValueError(f"duration {duration_s:.2f} s is too short for gesture {spec.name!r}")
    rep_len = span / repetitions
    times, angles, ypr, xys, depths = [], [], [], [], []
    for r in range(repetitions):
        t0 = start_s + r * rep_len
        stretch = rng.uniform(0.9, 1.0)
        offset = rng.uniform(0.0, 1.0 - stretch)
        jitter_xy = rng.uniform(-0.008, 0.008, 2) if spec.force != "calibration" else rng.uniform(-0.01, 0.01, 2)
        d_yaw, d_pitch, d_roll = rng.uniform(-6, 6), rng.uniform(-3, 3), rng.uniform(-4, 4)
        press, near = _force_depth(spec.force, rng)
        noise_deg = rng.normal(size=(15, 3)) * hand_poses.NOISE_STD_DEG * pose_noise
        for key in spec.keys:
            u = offset + stretch * key.u
            if r > 0 and key.u == 0.0:
                continue  # the previous repetition's last key holds the hover
            tk = t0 + u * rep_len
            ang = _angles(key.pose) if isinstance(key.pose, str) else np.asarray(key.pose, dtype=np.float64)
            ang = hand_poses.clip_to_joint_limits(ang + noise_deg)
            if isinstance(key.depth, str):
                d = {"press": press, "near": near, "hover": -HOVER_M}[key.depth]
            else:
                d = float(key.depth)
                if d == 0.0 and not spec.has_contact:
                    d = near * 0.6 - 0.004  # a no-contact gesture slows down above the pad
            times.append(tk)
            angles.append(ang)
            ypr.append((key.yaw + d_yaw, key.pitch + d_pitch, key.roll + d_roll))
            xys.append((spec.base_xy[0] + key.xy[0] + jitter_xy[0], spec.base_xy[1] + key.xy[1] + jitter_xy[1]))
            depths.append(d)
    times = np.asarray(times)
    order = np.argsort(times, kind="stable")
    times = times[order]
    keep = np.concatenate([[True], np.diff(times) > 1e-4])
    # Hold the first / last key from before the first trigger to after the end.
    idx = order[keep]
    kt = np.concatenate([[-1.0], times[keep], [duration_s + 1.0]])
    pick = np.concatenate([[idx[0]], idx, [idx[-1]]])
    return HandTrajectory(side, spec.anchor, kt, np.asarray(angles)[pick], np.asarray(ypr)[pick],
                          np.asarray(xys)[pick], np.asarray(depths)[pick], spec.keep_rotation_sense)


# -- participants ------------------------------------------------------------------

SKIN_TONES_LINEAR = np.array([
    [0.62, 0.42, 0.33],   # light
    [0.55, 0.35, 0.25],
    [0.44, 0.27, 0.18],   # medium
    [0.32, 0.19, 0.12],
    [0.20, 0.11, 0.07],   # dark
])
"""Linear-RGB skin albedos spanning light to dark tones; a participant's tone is a blend of two neighbours."""


@dataclass(frozen=True)
class Participant:
    """A simulated participant: `pid` (p_001 ..), `betas` (10,) hand shape,
    `skin_rgb` (3,) linear albedo, the release's participant fields, the
    head's nominal position (world metres) and the soft tissue's stiffness
    factor (1 = default)."""

    pid: str
    betas: np.ndarray
    skin_rgb: np.ndarray
    age: int
    height_cm: int
    weight_kg: int
    gender: str
    head_position: np.ndarray
    stiffness: float = 1.0

    def release_block(self, hand_side: str, sequence_name: str, exposure: int = 1, light_tubes: int = 2) -> dict:
        """The release's participant block of `sequence.json`."""
        return {"id": self.pid, "age": self.age, "height": self.height_cm, "weight": self.weight_kg,
                "gender": self.gender, "hand_side": hand_side, "exposure": exposure, "light_tubes": light_tubes,
                "sequence_name": sequence_name}

    def to_json(self, hands: list[str]) -> dict:
        return {"id": self.pid, "betas": [float(b) for b in self.betas], "skin_rgb_linear": [float(c) for c in self.skin_rgb],
                "hands": list(hands), "age": self.age, "height": self.height_cm, "weight": self.weight_kg,
                "gender": self.gender, "head_position_m": [float(c) for c in self.head_position],
                "tissue_stiffness_factor": float(self.stiffness)}


def sample_participant(index: int, rng: np.random.Generator, beta_std: float = 0.8, beta_max: float = 2.0
                       ) -> Participant:
    """Participant `index` (0-based -> p_001 ..): betas ~ N(0, beta_std^2)
    clipped to +- beta_max (the first components vary most), a skin tone, and
    the paper's participant statistics (ages 23-32, 160-194 cm, 51-95 kg)."""
    scale = np.array([1.0, 1.0, 0.9, 0.8, 0.8, 0.7, 0.7, 0.6, 0.5, 0.5])
    betas = np.clip(rng.normal(size=10) * beta_std * scale, -beta_max, beta_max)
    k = rng.uniform(0, len(SKIN_TONES_LINEAR) - 1)
    i = int(np.floor(k))
    w = k - i
    skin = (1 - w) * SKIN_TONES_LINEAR[i] + w * SKIN_TONES_LINEAR[min(i + 1, len(SKIN_TONES_LINEAR) - 1)]
    height = int(rng.integers(160, 195))
    head = np.array([rng.uniform(-0.03, 0.03), rng.uniform(0.27, 0.33),
                     -0.40 - 0.002 * (height - 174) + rng.uniform(-0.02, 0.02)])
    return Participant(
        pid=f"p_{index + 1:03d}", betas=betas, skin_rgb=skin, age=int(rng.integers(23, 33)), height_cm=height,
        weight_kg=int(rng.integers(51, 96)), gender=str(rng.choice(["female", "male"], p=[0.3, 0.7])),
        head_position=head, stiffness=float(rng.uniform(0.85, 1.15)))


# -- head-mounted camera --------------------------------------------------------------


@dataclass(frozen=True)
class HeadMotion:
    """Natural head motion: slow drift (sums of sinusoids, ~1-2 cm, ~1-2 deg),
    small jitter (~0.5 mm, ~0.1 deg), looking at a blend of the pad centre and
    the hand (followed with a lag)."""

    base_position: np.ndarray
    drift_amp_m: np.ndarray
    drift_freq_hz: np.ndarray
    drift_phase: np.ndarray
    look_amp_m: np.ndarray
    look_phase: np.ndarray
    roll_amp_rad: float
    roll_phase: float
    jitter_pos_m: np.ndarray
    """(K, 3) per-frame positional jitter (already smoothed)."""
    jitter_look_m: np.ndarray
    """(K, 3) per-frame jitter of the look-at point."""
    hand_weight: float = 0.45


def sample_head_motion(rng: np.random.Generator, base_position: np.ndarray, n_frames: int,
                       jitter_scale: float = 1.0) -> HeadMotion:
    def smooth(x, k=2):
        out = x.copy()
        for _ in range(k):
            out[1:-1] = 0.25 * out[:-2] + 0.5 * out[1:-1] + 0.25 * out[2:]
        return out

    jp = smooth(rng.normal(size=(n_frames, 3)) * 0.0006 * jitter_scale)
    jl = smooth(rng.normal(size=(n_frames, 3)) * 0.0012 * jitter_scale)
    return HeadMotion(
        base_position=np.asarray(base_position, dtype=np.float64),
        drift_amp_m=rng.uniform(0.006, 0.014, (3, 3)), drift_freq_hz=rng.uniform(0.12, 0.5, (3, 3)),
        drift_phase=rng.uniform(0, 2 * np.pi, (3, 3)), look_amp_m=rng.uniform(0.004, 0.012, (3, 2)),
        look_phase=rng.uniform(0, 2 * np.pi, (3, 2)), roll_amp_rad=float(np.deg2rad(rng.uniform(0.5, 2.0))),
        roll_phase=float(rng.uniform(0, 2 * np.pi)), jitter_pos_m=jp, jitter_look_m=jl)


def head_trajectory(head: HeadMotion, times_s: np.ndarray, hand_xyz: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """World -> ego colour camera poses at `times_s` (K,): (R (K, 3, 3), T (K, 3) metres).

    `hand_xyz` (K, 3): a hand point per frame (the palm), which the gaze
    follows with a lag of ~0.3 s (exponential smoothing)."""
    t = np.asarray(times_s, dtype=np.float64)
    K = len(t)
    drift = np.zeros((K, 3))
    for a in range(3):
        drift[:, a] = (head.drift_amp_m[a] * np.sin(2 * np.pi * head.drift_freq_hz[a] * t[:, None]
                                                      + head.drift_phase[a])).sum(axis=1)
    eye = head.base_position + drift + head.jitter_pos_m[:K]
    gaze = np.empty((K, 3))
    g = hand_xyz[0].copy()
    for k in range(K):
        dt = t[k] - t[k - 1] if k else 0.0
        a = 1 - np.exp(-dt / 0.3) if k else 1.0
        g = g + a * (hand_xyz[k] - g)
        gaze[k] = g
    look = (1 - head.hand_weight) * np.array([0.0, -0.005, 0.0]) + head.hand_weight * gaze
    wander = np.zeros((K, 3))
    for a in range(3):
        wander[:, a] = (head.look_amp_m[a] * np.sin(2 * np.pi * 0.2 * (a + 1) * t[:, None] + head.look_phase[a])).sum(1)
    look = look + wander + head.jitter_look_m[:K]
    roll = head.roll_amp_rad * np.sin(2 * np.pi * 0.15 * t + head.roll_phase)
    Rs, Ts = np.empty((K, 3, 3)), np.empty((K, 3))
    for k in range(K):
        Rs[k], Ts[k] = upright_look_at(eye[k], look[k], roll_rad=float(roll[k]))
    return Rs, Ts


__all__ = [
    "ANCHORS", "GESTURES", "GestureSpec", "HandTrajectory", "HeadMotion", "Key", "Participant", "SKIN_TONES_LINEAR",
    "TrajectorySample", "base_orientation", "build_trajectory", "gesture", "head_trajectory", "local_rotation",
    "sample_head_motion", "sample_participant",
]
