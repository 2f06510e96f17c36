"""MANO-format hand model: the platform's synthetic hand, MANO file I/O, LBS, PCA, poses, mesh tools.

Modules
-------
- ``model``: ``HandModel``, the frozen container of MANO's arrays (one side),
  and ``mirror_axis_angle``.
- ``synthetic``: ``synthetic_hand(side)``, a procedural MANO-format hand
  (778 vertices, 1538 faces, 16 joints, 10 shape directions, pose
  correctives, PCA, UV atlas) that needs no MANO licence.
- ``mano_io``: ``load_mano`` (official MANO_RIGHT/LEFT.pkl without chumpy,
  through a restricted unpickler; MANO_UV_*.obj for the UV layout) and
  ``save_mano_pickle`` (what ``smplx.MANO`` loads).
- ``lbs``: ``HandLayer``, the differentiable batched torch forward
  (standard MANO LBS as smplx computes it) returning ``HandOutput``.
- ``pca``: articulation (45) <-> n PCA coefficients (least squares).
- ``poses``: named articulations for the paper's gesture families, joint
  limits, a seeded sampler (what the rig simulator's motion draws from;
  imported lazily, so that importing this package does not load it);
  ``anatomy``: the canonical skeleton and joint frames they are defined in.
- ``prior``: the anatomical articulation prior (joint limits, couplings,
  GRASP-taxonomy poses) and its PCA, the synthetic hand's
  ``hands_components``; disjoint from ``poses`` by design.
- ``mesh``: edges, boundary loops, normals (torch), volume, self-intersection.

Conventions
-----------
Metres and radians. Canonical (rest) frame of a right hand, shared with
MANO's files: fingers along -x, palm facing -y (+y dorsal), thumb at +z; the
synthetic hand's wrist joint is at the origin (see ``synthetic``'s docstring
for its exact extents). Left hands mirror x. Poses are axis-angle, 16 joints x
3, global orientation first, flat-hand convention (``hands_mean`` is not
added); joint order is MANO's native one (0 wrist, 1-3 index, 4-6 middle, 7-9
pinky, 10-12 ring, 13-15 thumb); the 21 keypoints follow the release order
(``anatomy.KEYPOINT_ORDER``). UV coordinates follow OBJ: origin bottom-left,
v up; image row = (1 - v) * H.

Typical use::

    from egopressure.hand import HandLayer, synthetic_hand
    layer = HandLayer(synthetic_hand("right"))
    out = layer(betas, full_pose, transl=transl, displacement=displacement)
    out.vertices, out.keypoints, out.normals   # (B, 778, 3), (B, 21, 3), (B, 778, 3)
"""

from egopressure.hand.lbs import HandLayer, HandOutput, HandTensors, batch_rodrigues, lbs
from egopressure.hand.mano_io import load_mano, save_mano_pickle
from egopressure.hand.model import HandModel, mirror_axis_angle
from egopressure.hand.pca import articulation_to_pca, fit_articulation_pca, pca_to_articulation, project_articulation
from egopressure.hand.prior import anatomical_pca, prior_samples
from egopressure.hand.synthetic import synthetic_hand

_LAZY_POSES = ("named_pose", "named_poses", "sample_articulations")
"""Names re-exported from ``egopressure.hand.poses`` on first access (PEP 562), so that
building the hand model and its prior never imports the simulator's pose sampler."""


def __getattr__(name: str):
    if name in _LAZY_POSES:
        from egopressure.hand import poses

        return getattr(poses, name)
    raise AttributeError(f"module 'egopressure.hand' has no attribute {name!r}")


__all__ = [
    "HandLayer", "HandOutput", "HandTensors", "batch_rodrigues", "lbs",
    "load_mano", "save_mano_pickle",
    "HandModel", "mirror_axis_angle",
    "articulation_to_pca", "fit_articulation_pca", "pca_to_articulation", "project_articulation",
    "named_pose", "named_poses", "sample_articulations",
    "anatomical_pca", "prior_samples",
    "synthetic_hand",
]
