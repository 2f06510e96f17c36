"""An articulation prior built from hand anatomy only, and the PCA fitted to it.

Why this module exists
----------------------
The fitter optimises the articulation in the first ``n`` (25) directions of
the hand model's PCA (``hands_components``) and penalises large coefficients
(``FitConfig.weight_pose_prior``). If that PCA were fitted to the same pose
sampler that drives the rig simulator's motion (``egopressure.hand.poses``,
used by ``egopressure.synth.motion``), the simulated ground truth would lie
inside the fitter's subspace and prior by construction, and the simulator
would overstate how well the fit recovers real hands. So the prior here is
written from *disjoint* sources: the joint limits of
``egopressure.hand.anatomy``, published anatomical couplings and a set of
grasp / press poses written independently of ``poses.NAMED_POSES``.
Building it never imports ``egopressure.hand.poses`` nor any
``egopressure.synth`` module (a test checks ``sys.modules``); the joint-frame
conversion is re-implemented here from ``anatomy.joint_frames``.

Conventions
-----------
Right hand, canonical frame of ``egopressure.hand.anatomy`` (fingers -x,
dorsal +y, radial +z). An articulation is (..., 45) rad: joints 1..15 in
MANO's native order (1-3 index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15
thumb) x axis-angle, flat-hand convention (zero = the flat rest hand,
``hands_mean`` not added). Poses are written as anatomical angles (15, 3)
degrees, (flexion, abduction, twist) per joint in the joint frames of
``anatomy.joint_frames`` (positive flexion curls toward the palm, positive
finger abduction swings radially, toward the thumb; thumb flexion plus
abduction is palmar abduction, see ``anatomy``). For a left hand mirror with
``egopressure.hand.model.mirror_axis_angle``.

Pose set (``PRIOR_POSE_ANGLES``)
--------------------------------
Grasps follow the GRASP taxonomy of Feix, Romero, Schmiedmayer, Dollar and
Kragic, "The GRASP Taxonomy of Human Grasp Types", IEEE Transactions on
Human-Machine Systems 46(1):66-77, 2016 (grasp numbers in brackets): large
diameter [1], small diameter [2], medium wrap [3], power sphere [11],
precision disk [12], precision sphere [13], tripod [14], lateral pinch
[16], hook [18], platform [19], writing tripod [20], parallel extension
[22], tip pinch [24] and palmar pinch [9]. Contact (press) postures that the
taxonomy does not cover are the usual touch-surface ones: key press (curved
typing hand), finger tap, thumb press, index point, and the resting
"functional position" of the hand (MCP ~20, PIP ~30 deg, thumb in mild
palmar abduction). The angles are this module's own estimates from those
descriptions and figures, within ``anatomy.joint_limits_deg``.

Couplings (``apply_couplings``)
-------------------------------
- DIP flexion follows PIP flexion, DIP ~ 2/3 PIP (Rijpkema and Girard,
  "Computer animation of knowledge-based human grasping", SIGGRAPH 1991):
  the DIP stays within ``DIP_PIP_BAND_DEG`` of 2/3 of the PIP angle;
- the ring finger cannot flex far from its neighbours (shared flexor
  digitorum profundus, Lang and Schieber, "Human finger independence",
  J. Neurophysiol. 92, 2004): ring MCP flexion within
  ``RING_MIDDLE_MCP_DEG`` of the middle's, pinky within
  ``PINKY_RING_MCP_DEG`` of the ring's;
- finger abduction shrinks as the MCP flexes (the collateral ligaments
  tighten in flexion): the abduction range is scaled by
  ``1 - ABDUCTION_FLEXED_LOSS * clip(flexion, 0, 90) / 90``.

Sampler (``prior_angles`` / ``prior_samples``)
----------------------------------------------
Each sample is, with probability ``UNIFORM_FRACTION``, a uniform draw
inside the joint limits (drawn coupled: DIP around 2/3 PIP, ring and pinky
MCP around their neighbour's, abduction in the flexion-scaled range);
otherwise a pose of the set or, with probability ``BLEND_PROB``, a convex
blend of two, plus independent Gaussian per-joint angle noise
(``NOISE_STD_DEG``). Couplings are then enforced and the angles clipped to
the joint limits. ``anatomical_pca()`` fits ``pca.fit_articulation_pca`` to
``PRIOR_SAMPLES`` samples drawn with seed ``PRIOR_SEED`` (deterministic,
cached, read-only arrays).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.spatial.transform import Rotation

from egopressure.hand import anatomy
from egopressure.hand.pca import fit_articulation_pca

FINGERS: tuple[str, ...] = ("index", "middle", "ring", "pinky")
"""The four fingers (radial -> ulnar)."""

Finger = tuple[float, float, float, float]
"""(MCP flexion, MCP abduction, PIP flexion, DIP flexion), degrees."""
Thumb = tuple[float, float, float, float, float]
"""(CMC flexion, CMC abduction, CMC twist, MCP flexion, IP flexion), degrees."""


def digit_angles(fingers: dict[str, Finger], thumb: Thumb) -> np.ndarray:
    """(15, 3) degrees (flexion, abduction, twist) of joints 1..15 from per-digit angles.

    ``fingers`` must name all four fingers (``FINGERS``).
    """
    missing = set(FINGERS) - set(fingers)
    if missing:
        raise ValueError(f"digit_angles: fingers {sorted(missing)} missing")
    ang = np.zeros((15, 3))
    for name in FINGERS:
        mcp_f, mcp_a, pip_f, dip_f = fingers[name]
        j1, j2, j3 = anatomy.DIGIT_JOINTS[name]
        ang[j1 - 1] = (mcp_f, mcp_a, 0.0)
        ang[j2 - 1, 0] = pip_f
        ang[j3 - 1, 0] = dip_f
    cmc_f, cmc_a, cmc_t, mcp_f, ip_f = thumb
    j1, j2, j3 = anatomy.DIGIT_JOINTS["thumb"]
    ang[j1 - 1] = (cmc_f, cmc_a, cmc_t)
    ang[j2 - 1, 0] = mcp_f
    ang[j3 - 1, 0] = ip_f
    return ang


def _same(f: Finger, spread: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)) -> dict[str, Finger]:
    """All four fingers at ``f``, MCP abductions offset by ``spread`` (index, middle, ring, pinky)."""
    return {name: (f[0], f[1] + s, f[2], f[3]) for name, s in zip(FINGERS, spread)}


PRIOR_POSE_ANGLES: dict[str, np.ndarray] = {
    # -- GRASP taxonomy (Feix et al. 2016) ---------------------------------------------------
    "large_diameter": digit_angles(  # [1] power, palm opposition, thumb abducted around a big cylinder
        _same((42, 0, 48, 30), (3, 0, -3, -6)), (22, 38, 10, 8, 12)),
    "small_diameter": digit_angles(  # [2] power, closed around a thin cylinder
        {"index": (62, 0, 88, 55), "middle": (66, 0, 92, 58), "ring": (70, 0, 92, 60), "pinky": (74, -2, 90, 58)},
        (36, 28, 12, 28, 32)),
    "medium_wrap": digit_angles(  # [3]
        {"index": (50, 2, 66, 42), "middle": (54, 0, 72, 46), "ring": (58, -2, 74, 48), "pinky": (62, -5, 74, 48)},
        (28, 30, 8, 18, 24)),
    "power_sphere": digit_angles(  # [11] fingers spread around a ball
        {"index": (38, 11, 44, 28), "middle": (40, 2, 46, 30), "ring": (44, -8, 46, 30), "pinky": (48, -17, 44, 28)},
        (30, 36, 14, 14, 18)),
    "precision_disk": digit_angles(  # [12] pads on the rim of a lid
        {"index": (28, 14, 22, 14), "middle": (30, 3, 24, 16), "ring": (30, -10, 24, 16), "pinky": (32, -20, 22, 14)},
        (24, 40, 10, 8, 10)),
    "precision_sphere": digit_angles(  # [13] fingertips on a small ball
        {"index": (34, 8, 40, 26), "middle": (36, 0, 44, 28), "ring": (38, -7, 44, 28), "pinky": (40, -14, 42, 28)},
        (32, 38, 16, 12, 16)),
    "tripod": digit_angles(  # [14] thumb, index and middle pads; ring and pinky tucked
        {"index": (44, 2, 40, 24), "middle": (46, -3, 46, 30), "ring": (60, 0, 74, 48), "pinky": (64, -2, 78, 50)},
        (34, 30, 14, 18, 24)),
    "lateral_pinch": digit_angles(  # [16] key grip: thumb pad on the radial side of the curled index
        {"index": (52, 4, 70, 40), "middle": (62, 0, 82, 52), "ring": (68, 0, 88, 56), "pinky": (72, -3, 88, 56)},
        (8, -4, 2, 14, 18)),
    "hook": digit_angles(  # [18] bag handle: PIP/DIP flexed, MCP near straight, thumb idle
        _same((6, 0, 84, 56)), (4, 12, 0, 6, 6)),
    "platform": digit_angles(  # [19] flat hand under / on a surface, thumb lifted
        _same((-6, 0, 2, 0), (4, 0, -4, -9)), (-12, -6, -10, 0, -4)),
    "writing_tripod": digit_angles(  # [20] pen between thumb, index pad and middle's side
        {"index": (42, 0, 30, 10), "middle": (50, -5, 56, 30), "ring": (64, -3, 80, 52), "pinky": (70, -6, 84, 54)},
        (28, 28, 10, 24, 14)),
    "parallel_extension": digit_angles(  # [22] book held flat: MCPs flexed, fingers straight
        _same((52, 0, 4, 2)), (30, 30, 10, 10, 4)),
    "tip_pinch": digit_angles(  # [24] nail to nail: index DIP well flexed
        {"index": (48, 0, 56, 46), "middle": (38, 0, 52, 32), "ring": (42, 0, 56, 36), "pinky": (46, -3, 56, 36)},
        (34, 30, 10, 22, 40)),
    "palmar_pinch": digit_angles(  # [9] thumb and index pads, other fingers mostly open
        {"index": (44, 0, 30, 12), "middle": (22, 0, 26, 16), "ring": (22, -3, 26, 16), "pinky": (22, -8, 24, 14)},
        (36, 30, 6, 16, 14)),
    # -- contact / press postures on a touch surface ------------------------------------------
    "key_press": digit_angles(  # curved typing hand, the index striking a key
        {"index": (42, 0, 46, 28), "middle": (30, 0, 48, 30), "ring": (30, -2, 48, 30), "pinky": (32, -5, 44, 28)},
        (6, 8, 0, 10, 8)),
    "finger_tap": digit_angles(  # index tapping, the others lifted slightly
        {"index": (24, 0, 10, 4), "middle": (-8, 0, 6, 4), "ring": (-8, -2, 6, 4), "pinky": (-6, -6, 6, 4)},
        (0, 12, 0, 4, 4)),
    "thumb_press": digit_angles(  # thumb pad pressing down, fingers loosely curled out of the way
        _same((56, 0, 68, 44)), (-10, 18, -12, -4, -12)),
    "index_point": digit_angles(  # index extended, others curled, thumb over the middle phalanx
        {"index": (2, 2, 2, 0), "middle": (76, 0, 96, 62), "ring": (78, 0, 96, 62), "pinky": (80, -2, 92, 60)},
        (32, 26, 12, 30, 28)),
    "functional_rest": digit_angles(  # resting / functional position of the hand
        {"index": (18, 1, 28, 18), "middle": (22, 0, 32, 20), "ring": (26, -2, 34, 22), "pinky": (30, -4, 34, 22)},
        (12, 22, 4, 10, 10)),
}
"""The prior's pose set as (15, 3) anatomical angles, degrees (see the module docstring)."""


# -- couplings ------------------------------------------------------------------------------

DIP_PIP_RATIO = 2.0 / 3.0
"""DIP flexion per degree of PIP flexion (Rijpkema and Girard 1991)."""
DIP_PIP_BAND_DEG = 15.0
"""Allowed departure of the DIP from DIP_PIP_RATIO x PIP, degrees."""
RING_MIDDLE_MCP_DEG = 40.0
"""Largest |ring - middle| MCP flexion difference, degrees."""
PINKY_RING_MCP_DEG = 30.0
"""Largest |pinky - ring| MCP flexion difference, degrees."""
ABDUCTION_FLEXED_LOSS = 0.75
"""Fraction of the MCP abduction range lost at 90 deg of MCP flexion."""


def _joint(name: str, k: int) -> int:
    """Row (0..14) of joint k (0 proximal .. 2 distal) of digit ``name`` in a (15, 3) angle array."""
    return anatomy.DIGIT_JOINTS[name][k] - 1


def _check_angles(angles_deg) -> np.ndarray:
    ang = np.asarray(angles_deg, dtype=np.float64)
    if ang.shape[-2:] != (15, 3):
        raise ValueError(f"angles_deg must have shape (..., 15, 3), got {ang.shape}")
    return ang


def abduction_scale(mcp_flexion_deg) -> np.ndarray:
    """Factor (same shape) on a finger's MCP abduction range at MCP flexion ``mcp_flexion_deg`` (deg)."""
    return 1.0 - ABDUCTION_FLEXED_LOSS * np.clip(mcp_flexion_deg, 0.0, 90.0) / 90.0


def clip_to_limits(angles_deg) -> np.ndarray:
    """Anatomical angles (..., 15, 3) deg clipped to ``anatomy.joint_limits_deg``."""
    ang = _check_angles(angles_deg)
    lim = anatomy.joint_limits_deg()
    return np.clip(ang, lim[..., 0], lim[..., 1])


def apply_couplings(angles_deg) -> np.ndarray:
    """Anatomical angles (..., 15, 3) deg with the couplings enforced, then clipped to the joint limits.

    Values already inside the coupling bands are unchanged; the others move
    to the nearest band edge (see the module docstring).
    """
    ang = _check_angles(angles_deg).copy()
    lim = anatomy.joint_limits_deg()
    for name in FINGERS:
        pip, dip = ang[..., _joint(name, 1), 0], ang[..., _joint(name, 2), 0]
        ang[..., _joint(name, 2), 0] = np.clip(dip, DIP_PIP_RATIO * pip - DIP_PIP_BAND_DEG,
                                               DIP_PIP_RATIO * pip + DIP_PIP_BAND_DEG)
    middle = ang[..., _joint("middle", 0), 0]
    ring = np.clip(ang[..., _joint("ring", 0), 0], middle - RING_MIDDLE_MCP_DEG, middle + RING_MIDDLE_MCP_DEG)
    ang[..., _joint("ring", 0), 0] = ring
    ang[..., _joint("pinky", 0), 0] = np.clip(ang[..., _joint("pinky", 0), 0],
                                              ring - PINKY_RING_MCP_DEG, ring + PINKY_RING_MCP_DEG)
    ang = np.clip(ang, lim[..., 0], lim[..., 1])
    for name in FINGERS:
        j = _joint(name, 0)
        s = abduction_scale(ang[..., j, 0])
        ang[..., j, 1] = np.clip(ang[..., j, 1], lim[j, 1, 0] * s, lim[j, 1, 1] * s)
    return ang


# -- conversion (anatomy's joint frames; re-implemented so that the prior needs no pose library) --


def angles_to_articulation(angles_deg) -> np.ndarray:
    """Anatomical angles (..., 15, 3) deg (flexion, abduction, twist) -> articulation (..., 45) rad.

    Joint j's rotation is ``F_j^T Ry(flexion) Rz(abduction) Rx(twist) F_j``,
    ``F_j`` the frame (rows a, lat, dor) of ``anatomy.joint_frames``:
    intrinsic Y-Z-X Euler angles in the joint's local basis, as documented in
    ``egopressure.hand.anatomy``.
    """
    ang = _check_angles(angles_deg)
    lead = ang.shape[:-2]
    frames = anatomy.joint_frames()[1:]  # (15, 3, 3)
    local = Rotation.from_euler("YZX", ang.reshape(-1, 3), degrees=True).as_matrix().reshape(-1, 15, 3, 3)
    world = frames.transpose(0, 2, 1)[None] @ local @ frames[None]
    return Rotation.from_matrix(world.reshape(-1, 3, 3)).as_rotvec().reshape(*lead, 45)


def prior_pose(name: str) -> np.ndarray:
    """Articulation (45,) rad of the prior's pose ``name`` (right hand, flat-hand convention)."""
    try:
        return angles_to_articulation(PRIOR_POSE_ANGLES[name])
    except KeyError:
        raise KeyError(f"unknown prior pose {name!r}; known: {sorted(PRIOR_POSE_ANGLES)}") from None


# -- sampler --------------------------------------------------------------------------------

NOISE_STD_DEG = np.array([10.0, 5.0, 4.0])
"""Std of the independent per-joint noise (flexion, abduction, twist), degrees."""
BLEND_PROB = 0.5
"""Probability that a non-uniform sample blends two poses of the set."""
UNIFORM_FRACTION = 0.2
"""Probability that a sample is a coupled uniform draw inside the joint limits."""


def _uniform_angles(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 15, 3) deg drawn uniformly inside the joint limits, coupled (DIP, ring / pinky MCP, abduction)."""
    lim = anatomy.joint_limits_deg()
    ang = rng.uniform(lim[..., 0], lim[..., 1], size=(n, 15, 3))
    for name in FINGERS:
        pip = ang[:, _joint(name, 1), 0]
        ang[:, _joint(name, 2), 0] = DIP_PIP_RATIO * pip + rng.uniform(-DIP_PIP_BAND_DEG, DIP_PIP_BAND_DEG, n)
    ring = ang[:, _joint("middle", 0), 0] + rng.uniform(-RING_MIDDLE_MCP_DEG, RING_MIDDLE_MCP_DEG, n)
    ang[:, _joint("ring", 0), 0] = ring
    ang[:, _joint("pinky", 0), 0] = ring + rng.uniform(-PINKY_RING_MCP_DEG, PINKY_RING_MCP_DEG, n)
    ang = np.clip(ang, lim[..., 0], lim[..., 1])
    for name in FINGERS:
        j = _joint(name, 0)
        s = abduction_scale(ang[:, j, 0])
        ang[:, j, 1] = rng.uniform(lim[j, 1, 0] * s, lim[j, 1, 1] * s)
    return apply_couplings(ang)


def prior_angles(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 15, 3) deg anatomical angles drawn from the prior (see the module docstring).

    ``rng`` is a seeded ``numpy.random.Generator``; every sample is inside
    ``anatomy.joint_limits_deg`` and satisfies the couplings.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    table = np.stack(list(PRIOR_POSE_ANGLES.values()))  # (P, 15, 3)
    a = rng.integers(0, len(table), size=n)
    b = rng.integers(0, len(table), size=n)
    lam = np.where(rng.random(n) < BLEND_PROB, rng.random(n), 0.0)[:, None, None]
    ang = (1 - lam) * table[a] + lam * table[b] + rng.normal(size=(n, 15, 3)) * NOISE_STD_DEG
    ang = apply_couplings(ang)
    uniform = rng.random(n) < UNIFORM_FRACTION
    ang[uniform] = _uniform_angles(rng, int(uniform.sum()))
    return ang


def prior_samples(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 45) rad articulations drawn from the prior (right hand, flat-hand convention, MANO joint order)."""
    return angles_to_articulation(prior_angles(rng, n))


PRIOR_SAMPLES = 6000
"""Number of prior samples the PCA is fitted to."""
PRIOR_SEED = 0
"""Seed of the PCA's samples."""


def anatomical_pca() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The articulation PCA of the anatomical prior (right hand).

    Returns ``components`` (45, 45) orthonormal rows, ``mean`` (45,) rad,
    ``explained`` (45,) (cumulative energy fraction, see
    ``pca.fit_articulation_pca``) and the samples' coefficients
    (PRIOR_SAMPLES, 45) (MANO's ``hands_coeffs``), from ``prior_samples``
    with seed PRIOR_SEED. Deterministic; cached; the arrays are read-only.
    """
    return _anatomical_pca()


@functools.lru_cache(maxsize=1)
def _anatomical_pca():
    samples = prior_samples(np.random.default_rng(PRIOR_SEED), PRIOR_SAMPLES)
    comps, mean, explained = fit_articulation_pca(samples)
    coeffs = samples @ comps.T
    for arr in (comps, mean, explained, coeffs):
        arr.setflags(write=False)
    return comps, mean, explained, coeffs


__all__ = [
    "ABDUCTION_FLEXED_LOSS", "BLEND_PROB", "DIP_PIP_BAND_DEG", "DIP_PIP_RATIO", "NOISE_STD_DEG",
    "PINKY_RING_MCP_DEG", "PRIOR_POSE_ANGLES", "PRIOR_SAMPLES", "PRIOR_SEED", "RING_MIDDLE_MCP_DEG",
    "UNIFORM_FRACTION", "abduction_scale", "anatomical_pca", "angles_to_articulation", "apply_couplings",
    "clip_to_limits", "digit_angles", "prior_angles", "prior_pose", "prior_samples",
]
