"""Canonical hand anatomy shared by the synthetic hand and the pose library.

Everything here is for the **right** hand in the canonical (rest-pose) frame,
metres, which is MANO's own frame:

- ``-x``: the fingers point along -x (distal direction); the wrist is at +x.
- ``+y``: dorsal (back of the hand, fingernails); the palm faces ``-y``.
- ``+z``: radial (thumb side); the little finger is on the ``-z`` side.

The synthetic hand puts its wrist joint at the origin. A real MANO file uses
the same axes with its wrist joint near (0.096, 0.006, 0.006) m.

A left hand is the mirror image in x: points ``(x, y, z) -> (-x, y, z)``, and
axis-angle rotations ``(ax, ay, az) -> (ax, -ay, -az)`` (see
``egopressure.hand.model.mirror_axis_angle``).

Joint order is MANO's native one:
0 wrist, 1-3 index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb (each
proximal -> distal). Each non-root joint has an anatomical frame
``(a, lat, dor)`` (rows of a 3 x 3 matrix, right-handed: ``dor = a x lat``):

- ``a``: along the bone that the joint moves (distal direction);
- ``lat``: the flexion axis; a positive rotation about it curls the digit
  toward the palm (flexion), negative is extension;
- ``dor``: the abduction axis; a positive rotation about it swings the bone
  toward ``lat`` (``dor x a = lat``): radially (toward the thumb) for the
  fingers. The thumb's nail is tilted 45 deg (``THUMB_NAIL_TILT_DEG``), so its
  flexion moves the tip palmar and toward the fingers, its abduction palmar
  and away from the index; flexion plus abduction together is palmar
  abduction, the start of opposition (pinch, grasp, fist).

Anatomical angles per joint are (flexion, abduction, twist) in radians and map
to a rotation ``R = F^T Ry(flexion) Rz(abduction) Rx(twist) F`` where ``F`` has
the frame as rows (intrinsic Y-Z-X Euler angles in the local basis
``x = a, y = lat, z = dor``).
"""

from __future__ import annotations

import numpy as np

NUM_JOINTS = 16
"""MANO's 16 skinning joints (wrist + 15 finger joints)."""

JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "index1", "index2", "index3",
    "middle1", "middle2", "middle3",
    "pinky1", "pinky2", "pinky3",
    "ring1", "ring2", "ring3",
    "thumb1", "thumb2", "thumb3",
)
"""Native MANO joint names; index i is joint i."""

PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], dtype=np.int64)
"""Kinematic tree (16,): parent of each joint, -1 for the wrist (MANO's kintree_table[0])."""

DIGITS: tuple[str, ...] = ("index", "middle", "pinky", "ring", "thumb")
"""Digits in MANO's joint order."""

DIGIT_JOINTS: dict[str, tuple[int, int, int]] = {
    "index": (1, 2, 3),
    "middle": (4, 5, 6),
    "pinky": (7, 8, 9),
    "ring": (10, 11, 12),
    "thumb": (13, 14, 15),
}
"""Joint ids of each digit, proximal -> distal (MCP, PIP, DIP; thumb CMC, MCP, IP)."""

TIP_ORDER: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")
"""Order of the 5 tip vertex ids (``HandModel.tip_vertex_ids``)."""

KEYPOINT_ORDER = np.array(
    [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20], dtype=np.int64
)
"""21 release keypoints from ``concat(16 joints, 5 tips)``: 0 wrist; 1-4 thumb;
5-8 index; 9-12 middle; 13-16 ring; 17-20 pinky (base -> tip)."""

KEYPOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb1", "thumb2", "thumb3", "thumb4",
    "index1", "index2", "index3", "index4",
    "middle1", "middle2", "middle3", "middle4",
    "ring1", "ring2", "ring3", "ring4",
    "pinky1", "pinky2", "pinky3", "pinky4",
)


def _from_s(s: float, y: float, z: float) -> np.ndarray:
    """(distance along the hand s, dorsal y, radial z) -> canonical (x, y, z)."""
    return np.array([-s, y, z], dtype=np.float64)


# ----------------------------------------------------------------------------
# The canonical right-hand skeleton (mean shape of the synthetic hand).
# Fingers: MCP position, fan angle in the palm plane (+ toward the thumb) and
# phalanx lengths (proximal, middle, distal-to-tip).
FINGER_MCP: dict[str, np.ndarray] = {
    "index": _from_s(0.0880, 0.0000, 0.0270),
    "middle": _from_s(0.0910, 0.0010, 0.0065),
    "ring": _from_s(0.0870, 0.0000, -0.0130),
    "pinky": _from_s(0.0800, -0.0020, -0.0310),
}
FINGER_FAN_DEG: dict[str, float] = {"index": 3.0, "middle": 0.0, "ring": -3.5, "pinky": -8.0}
FINGER_LENGTHS: dict[str, tuple[float, float, float]] = {
    "index": (0.0430, 0.0250, 0.0220),
    "middle": (0.0450, 0.0280, 0.0225),
    "ring": (0.0430, 0.0270, 0.0220),
    "pinky": (0.0340, 0.0200, 0.0200),
}
# Thumb: CMC, MCP, IP joints and the tip (the thumb lies in the palm plane,
# abducted ~37 deg from the fingers and slightly palmar, as in MANO's rest pose).
THUMB_POINTS: tuple[np.ndarray, ...] = (
    _from_s(0.0240, -0.0120, 0.0200),  # CMC (joint 13)
    _from_s(0.0500, -0.0180, 0.0460),  # MCP (joint 14)
    _from_s(0.0730, -0.0215, 0.0610),  # IP (joint 15)
    _from_s(0.0940, -0.0240, 0.0730),  # tip
)
THUMB_NAIL_TILT_DEG = 45.0
"""Rotation of the thumb nail from dorsal (+y) toward radial, about the thumb axis."""


def finger_direction(name: str) -> np.ndarray:
    """Unit distal direction (3,) of a finger in the rest pose."""
    ang = np.deg2rad(FINGER_FAN_DEG[name])
    return np.array([-np.cos(ang), 0.0, np.sin(ang)])


def finger_points(name: str) -> np.ndarray:
    """(4, 3) m: MCP, PIP, DIP and tip of a finger in the rest pose."""
    d = finger_direction(name)
    mcp = FINGER_MCP[name]
    lp, lm, ld = FINGER_LENGTHS[name]
    return np.stack([mcp, mcp + lp * d, mcp + (lp + lm) * d, mcp + (lp + lm + ld) * d])


def digit_points(name: str) -> np.ndarray:
    """(4, 3) m: the 3 joints of a digit and its tip, rest pose."""
    if name == "thumb":
        return np.stack(THUMB_POINTS)
    return finger_points(name)


def rest_joints() -> np.ndarray:
    """(16, 3) m: canonical joint centres in MANO's native order (wrist at origin)."""
    joints = np.zeros((NUM_JOINTS, 3))
    for name in DIGITS:
        joints[list(DIGIT_JOINTS[name])] = digit_points(name)[:3]
    return joints


def thumb_nail_normal(axis: np.ndarray) -> np.ndarray:
    """Unit nail normal (3,) of a thumb segment with unit direction ``axis``.

    Dorsal (+y) tilted by THUMB_NAIL_TILT_DEG away from the fingers, so the
    thumb pad faces the fingers and the palm (opposable).
    """
    toward_fingers = np.cross(axis, [0.0, 1.0, 0.0])
    toward_fingers /= np.linalg.norm(toward_fingers)
    tilt = np.deg2rad(THUMB_NAIL_TILT_DEG)
    n = np.cos(tilt) * np.array([0.0, 1.0, 0.0]) - np.sin(tilt) * toward_fingers
    n -= axis * (n @ axis)
    return n / np.linalg.norm(n)


def joint_frames() -> np.ndarray:
    """(16, 3, 3) anatomical frames, rows (a, lat, dor); row 0 (wrist) is identity.

    ``a`` is the direction of the bone distal to the joint, ``dor`` the dorsal
    (nail) direction orthogonal to it and ``lat = dor x a`` the flexion axis.
    """
    frames = np.zeros((NUM_JOINTS, 3, 3))
    frames[0] = np.eye(3)
    for name in DIGITS:
        pts = digit_points(name)
        for k, j in enumerate(DIGIT_JOINTS[name]):
            a = pts[k + 1] - pts[k]
            a /= np.linalg.norm(a)
            if name == "thumb":
                dor = thumb_nail_normal(a)
            else:
                dor = np.array([0.0, 1.0, 0.0]) - a * a[1]
                dor /= np.linalg.norm(dor)
            lat = np.cross(dor, a)
            frames[j] = np.stack([a, lat, dor])
    return frames


# ----------------------------------------------------------------------------
# Joint limits, degrees, (flexion, abduction, twist) per joint: (lo, hi).
_FINGER_LIMITS_DEG = {
    "mcp": ((-25.0, 90.0), (-20.0, 20.0), (-10.0, 10.0)),
    "pip": ((-5.0, 105.0), (-5.0, 5.0), (-5.0, 5.0)),
    "dip": ((-10.0, 80.0), (-5.0, 5.0), (-5.0, 5.0)),
}
_THUMB_LIMITS_DEG = {
    "cmc": ((-20.0, 55.0), (-30.0, 40.0), (-25.0, 45.0)),
    "mcp": ((-15.0, 60.0), (-10.0, 15.0), (-10.0, 10.0)),
    "ip": ((-20.0, 80.0), (-5.0, 5.0), (-5.0, 5.0)),
}


def joint_limits_deg() -> np.ndarray:
    """(15, 3, 2) degrees: [lo, hi] of (flexion, abduction, twist) for joints 1..15."""
    lim = np.zeros((15, 3, 2))
    for name in DIGITS:
        kinds = ("cmc", "mcp", "ip") if name == "thumb" else ("mcp", "pip", "dip")
        table = _THUMB_LIMITS_DEG if name == "thumb" else _FINGER_LIMITS_DEG
        for j, kind in zip(DIGIT_JOINTS[name], kinds):
            lim[j - 1] = np.array(table[kind])
    # The little finger abducts further than the others.
    lim[DIGIT_JOINTS["pinky"][0] - 1, 1] = (-35.0, 20.0)
    return lim
