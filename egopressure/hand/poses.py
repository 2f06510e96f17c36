"""Named articulation poses for the paper's gesture families, and a sampler.

An articulation is MANO's 45-D hand pose: 15 joints (1..15, MANO order) x
axis-angle (rad), flat-hand convention (zero = the flat rest hand; MANO's
``hands_mean`` is not added). Poses are written as anatomical angles per joint
(flexion, abduction, twist; degrees) in the joint frames of
``egopressure.hand.anatomy`` and converted with ``angles_to_articulation``.
They are defined for the right hand in the canonical frame (which MANO's files
share); for a left hand use ``egopressure.hand.model.mirror_axis_angle``.

Named poses (``NAMED_POSES``; the gesture each serves in brackets):

- ``flat``: the rest pose (press flat one-by-one, touch);
- ``spread``: fingers abducted, thumb radially abducted (calibration routine);
- ``relaxed``: light natural flexion (no-contact, pull towards / push away);
- ``index_point``: index straight, other fingers curled (index press, draw word);
- ``pinch``: thumb and index pads together (pinch thumb-down, pinch zoom);
- ``cupped``: all joints moderately flexed (press cupped one-by-one);
- ``palm_press``: fingers slightly hyperextended (press palm);
- ``fingers_press``: fingertips down, palm raised (press fingers);
- ``grasp_edge_curled_thumb_down`` / ``grasp_edge_curled_thumb_up`` /
  ``grasp_edge_uncurled_thumb_down``: the grasp-edge variants;
- ``fist``: a loose fist (fingers curled short of touching the palm).

``sample_articulations`` draws plausible variations: a named pose or a blend of
two, plus per-joint angle noise, clipped to ``anatomy.joint_limits_deg``.

All named poses are free of self-intersection on the synthetic hand (a test
checks it). The thumb reaches the fingers through palmar abduction (CMC
flexion and abduction together, see ``anatomy``): on an LBS mesh the first
web cannot fold, so pure CMC flexion or adduction much beyond ~15 deg from
the rest pose makes the web self-intersect. Sampled articulations are not
checked for self-intersection.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from egopressure.hand import anatomy

FingerAngles = tuple[float, float, float, float]
"""(MCP flexion, MCP abduction, PIP flexion, DIP flexion), degrees."""
ThumbAngles = tuple[float, float, float, float, float]
"""(CMC flexion, CMC abduction, CMC twist, MCP flexion, IP flexion), degrees."""


def pose_angles(fingers: dict[str, FingerAngles], thumb: ThumbAngles) -> np.ndarray:
    """(15, 3) degrees, (flexion, abduction, twist) of joints 1..15 from per-digit angles.

    ``fingers`` maps "index", "middle", "ring", "pinky" to FingerAngles;
    missing fingers are flat.
    """
    ang = np.zeros((15, 3))
    for name in ("index", "middle", "ring", "pinky"):
        mf, ma, pf, df = fingers.get(name, (0.0, 0.0, 0.0, 0.0))
        j1, j2, j3 = anatomy.DIGIT_JOINTS[name]
        ang[j1 - 1] = (mf, ma, 0.0)
        ang[j2 - 1] = (pf, 0.0, 0.0)
        ang[j3 - 1] = (df, 0.0, 0.0)
    cf, ca, ct, mf, ipf = thumb
    j1, j2, j3 = anatomy.DIGIT_JOINTS["thumb"]
    ang[j1 - 1] = (cf, ca, ct)
    ang[j2 - 1] = (mf, 0.0, 0.0)
    ang[j3 - 1] = (ipf, 0.0, 0.0)
    return ang


def _all(angles: FingerAngles) -> dict[str, FingerAngles]:
    return {name: angles for name in ("index", "middle", "ring", "pinky")}


NAMED_POSE_ANGLES: dict[str, np.ndarray] = {
    "flat": pose_angles({}, (0, 0, 0, 0, 0)),
    "spread": pose_angles(
        {"index": (0, 12, 0, 0), "middle": (0, 2, 0, 0), "ring": (0, -10, 0, 0), "pinky": (0, -22, 0, 0)},
        (-20, 15, 0, -5, 0)),
    "relaxed": pose_angles(
        {"index": (15, 0, 25, 12), "middle": (20, 0, 30, 15), "ring": (25, 0, 32, 15), "pinky": (30, -3, 35, 18)},
        (15, 10, 0, 15, 10)),
    "index_point": pose_angles(
        {"index": (5, 0, 5, 0), "middle": (70, 0, 85, 45), "ring": (70, 0, 85, 45), "pinky": (70, 0, 85, 45)},
        (27, 22, 0, 30, 20)),
    "pinch": pose_angles(
        {"index": (63, 0, 43, 37), "middle": (30, 0, 40, 20), "ring": (35, 0, 45, 20), "pinky": (40, 0, 45, 20)},
        (31, 23, -5, 14, 34)),
    "cupped": pose_angles(
        {"index": (30, 3, 25, 15), "middle": (30, 0, 25, 15), "ring": (30, -2, 25, 15), "pinky": (30, -5, 25, 15)},
        (20, 15, 0, 15, 15)),
    "palm_press": pose_angles(
        {"index": (-10, 5, 0, 0), "middle": (-10, 0, 0, 0), "ring": (-10, -5, 0, 0), "pinky": (-10, -10, 0, 0)},
        (-10, 10, 0, 0, 0)),
    "fingers_press": pose_angles(_all((35, 0, 35, 10)), (15, 10, 0, 15, 10)),
    "grasp_edge_curled_thumb_down": pose_angles(_all((70, 0, 85, 45)), (35, 30, 0, 30, 20)),
    "grasp_edge_curled_thumb_up": pose_angles(_all((70, 0, 85, 45)), (-20, 5, 0, 0, 0)),
    "grasp_edge_uncurled_thumb_down": pose_angles(_all((10, 0, 10, 5)), (30, 35, 0, 40, 20)),
    "fist": pose_angles(_all((80, 0, 95, 55)), (30, 30, 0, 45, 35)),
}
"""Named poses as (15, 3) anatomical angles in degrees."""


def angles_to_articulation(angles_deg: np.ndarray) -> np.ndarray:
    """Anatomical angles (..., 15, 3) deg (flexion, abduction, twist) -> articulation (..., 45) rad.

    Joint j's rotation is ``F_j^T Ry(flexion) Rz(abduction) Rx(twist) F_j``
    with ``F_j`` the anatomical frame (rows a, lat, dor) of ``anatomy.joint_frames``.
    """
    ang = np.asarray(angles_deg, dtype=np.float64)
    if ang.shape[-2:] != (15, 3):
        raise ValueError(f"angles_deg must have shape (..., 15, 3), got {ang.shape}")
    lead = ang.shape[:-2]
    frames = anatomy.joint_frames()[1:]  # (15, 3, 3)
    flat = ang.reshape(-1, 15, 3)
    # Intrinsic Euler "YZX" in the local basis (x = a, y = lat, z = dor): flexion
    # first, abduction in the middle (|abduction| < 90 deg keeps the inverse unique).
    local = Rotation.from_euler("YZX", flat.reshape(-1, 3), degrees=True).as_matrix()
    local = local.reshape(-1, 15, 3, 3)
    world = frames.transpose(0, 2, 1)[None] @ local @ frames[None]
    aa = Rotation.from_matrix(world.reshape(-1, 3, 3)).as_rotvec()
    return aa.reshape(*lead, 45)


def articulation_to_angles(articulation: np.ndarray) -> np.ndarray:
    """Inverse of ``angles_to_articulation``: (..., 45) rad -> (..., 15, 3) deg."""
    aa = np.asarray(articulation, dtype=np.float64)
    if aa.shape[-1] != 45:
        raise ValueError(f"articulation must have shape (..., 45), got {aa.shape}")
    lead = aa.shape[:-1]
    frames = anatomy.joint_frames()[1:]
    world = Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(-1, 15, 3, 3)
    local = frames[None] @ world @ frames.transpose(0, 2, 1)[None]
    yzx = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_euler("YZX", degrees=True)
    return yzx.reshape(*lead, 15, 3)


def clip_to_joint_limits(angles_deg: np.ndarray) -> np.ndarray:
    """Clip anatomical angles (..., 15, 3) deg to ``anatomy.joint_limits_deg``."""
    lim = anatomy.joint_limits_deg()
    return np.clip(angles_deg, lim[..., 0], lim[..., 1])


def named_pose(name: str) -> np.ndarray:
    """The named articulation (45,) rad (right hand, flat-hand convention)."""
    try:
        return angles_to_articulation(NAMED_POSE_ANGLES[name])
    except KeyError:
        raise KeyError(f"unknown pose {name!r}; known: {sorted(NAMED_POSE_ANGLES)}") from None


def named_poses() -> dict[str, np.ndarray]:
    """All named articulations, name -> (45,) rad."""
    return {name: named_pose(name) for name in NAMED_POSE_ANGLES}


NOISE_STD_DEG = np.array([8.0, 4.0, 3.0])
"""Default per-joint noise (flexion, abduction, twist), degrees."""


def sample_articulations(rng: np.random.Generator, n: int, names=None,
                         noise_std_deg: np.ndarray = NOISE_STD_DEG, blend_prob: float = 0.5) -> np.ndarray:
    """(n, 45) rad articulations around the named poses, within joint limits.

    Each sample starts from a named pose (uniformly among ``names``, all by
    default) or, with probability ``blend_prob``, from a random convex blend
    of two of them (in angle space); adds Gaussian angle noise (std
    ``noise_std_deg`` for flexion, abduction, twist) and is clipped to the
    joint limits. ``rng`` is a seeded ``numpy.random.Generator``.
    """
    names = list(NAMED_POSE_ANGLES) if names is None else list(names)
    table = np.stack([NAMED_POSE_ANGLES[nm] for nm in names])  # (P, 15, 3)
    a = rng.integers(0, len(names), size=n)
    b = rng.integers(0, len(names), size=n)
    lam = np.where(rng.random(n) < blend_prob, rng.random(n), 0.0)[:, None, None]
    ang = (1 - lam) * table[a] + lam * table[b]
    ang = ang + rng.normal(size=ang.shape) * np.asarray(noise_std_deg, dtype=np.float64)
    return angles_to_articulation(clip_to_joint_limits(ang))
