"""The MANO-format hand model: one frozen container of MANO's arrays.

``HandModel`` holds exactly what a MANO pickle holds (plus the UV layout and the
tip vertices), as read-only numpy arrays in metres. It is produced by
``egopressure.hand.synthetic.synthetic_hand`` (the platform's own hand) or by
``egopressure.hand.mano_io.load_mano`` (an official MANO file), and consumed by
``egopressure.hand.lbs.HandLayer`` (the differentiable forward).

Shapes (V = 778 vertices, F = 1538 faces, J = 16 joints):

- ``v_template`` (V, 3) m: rest (flat-hand, zero-shape) vertices;
- ``shapedirs`` (V, 3, 10) m per unit beta: shape blend shapes;
- ``posedirs`` (V, 3, 135) m: pose correctives, column ``9 * (j - 1) + 3 * r + c``
  multiplies ``(R_j - I)[r, c]`` of non-root joint j;
- ``J_regressor`` (J, V), dense, rows sum to 1: joints from (shaped) vertices;
- ``weights`` (V, J), rows sum to 1: skinning weights;
- ``parents`` (J,) int: kinematic tree, -1 for the wrist (MANO's kintree_table[0]);
- ``faces`` (F, 3) int64, counter-clockwise seen from outside;
- ``hands_components`` (45, 45): PCA basis of the articulation, one component
  per row (not assumed orthonormal);
- ``hands_mean`` (45,) rad: mean articulation (not added in the flat-hand
  convention that the platform uses);
- ``tip_vertex_ids`` (5,) int: fingertip vertices, order thumb, index, middle,
  ring, pinky;
- ``uv_coords`` (Nuv, 2) in [0, 1], OBJ convention (origin bottom-left, v up;
  image row = (1 - v) * H); ``uv_faces`` (F, 3) indexes them (seams allowed).
  Both are empty ((0, 2), (0, 3)) for a MANO file loaded without its UV OBJ.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from egopressure.hand import anatomy

NUM_VERTICES = 778
NUM_FACES = 1538
NUM_JOINTS = anatomy.NUM_JOINTS
NUM_BETAS = 10
NUM_POSE_BASIS = 9 * (NUM_JOINTS - 1)
SIDES = ("right", "left")

_ARRAY_FIELDS = (
    "v_template", "shapedirs", "posedirs", "J_regressor", "weights", "parents", "faces",
    "hands_components", "hands_mean", "tip_vertex_ids", "uv_coords", "uv_faces",
)


def _readonly(a: np.ndarray, dtype) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class HandModel:
    """MANO's arrays for one hand side (see the module docstring for shapes)."""

    side: str
    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray
    tip_vertex_ids: np.ndarray
    uv_coords: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    uv_faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))
    name: str = "hand"
    """Free-form origin label, e.g. "synthetic" or the file it was loaded from."""

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise ValueError(f"side must be 'right' or 'left', got {self.side!r}")
        ints = {"parents", "faces", "tip_vertex_ids", "uv_faces"}
        for name in _ARRAY_FIELDS:
            value = getattr(self, name)
            dtype = np.int64 if name in ints else np.float64
            object.__setattr__(self, name, _readonly(value, dtype))
        self.validate()

    # ------------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[2]

    @property
    def has_uv(self) -> bool:
        return self.uv_coords.shape[0] > 0

    @property
    def kintree_table(self) -> np.ndarray:
        """(2, 16) MANO's kintree_table: parents (root = 2**32 - 1) over joint ids."""
        parents = self.parents.astype(np.int64).copy()
        parents[parents < 0] = 2**32 - 1
        return np.stack([parents, np.arange(parents.shape[0], dtype=np.int64)])

    def validate(self) -> None:
        """Raise ValueError naming the field whose shape or content is wrong."""
        v = self.v_template.shape[0]
        j = self.J_regressor.shape[0]
        expect = {
            "v_template": (v, 3),
            "posedirs": (v, 3, 9 * (j - 1)),
            "J_regressor": (j, v),
            "weights": (v, j),
            "parents": (j,),
            "hands_components": (45, 45),
            "hands_mean": (45,),
            "tip_vertex_ids": (5,),
        }
        for name, shape in expect.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {getattr(self, name).shape}")
        if self.shapedirs.ndim != 3 or self.shapedirs.shape[:2] != (v, 3):
            raise ValueError(f"shapedirs must have shape ({v}, 3, n_betas), got {self.shapedirs.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {self.faces.shape}")
        if self.faces.min() < 0 or self.faces.max() >= v:
            raise ValueError("faces index vertices out of range")
        if self.parents[0] != -1 or np.any(self.parents[1:] >= np.arange(1, j)):
            raise ValueError("parents must have -1 at the root and each parent before its child")
        if self.tip_vertex_ids.min() < 0 or self.tip_vertex_ids.max() >= v:
            raise ValueError("tip_vertex_ids index vertices out of range")
        if self.uv_coords.ndim != 2 or self.uv_coords.shape[1] != 2:
            raise ValueError(f"uv_coords must have shape (Nuv, 2), got {self.uv_coords.shape}")
        if self.has_uv:
            if self.uv_faces.shape != self.faces.shape:
                raise ValueError(f"uv_faces must have shape {self.faces.shape}, got {self.uv_faces.shape}")
            if self.uv_faces.min() < 0 or self.uv_faces.max() >= self.uv_coords.shape[0]:
                raise ValueError("uv_faces index uv_coords out of range")

    def replace(self, **changes) -> "HandModel":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def astype(self, dtype) -> "HandModel":
        """A copy whose float arrays are rounded through ``dtype`` (e.g. float32)."""
        floats = {n: np.asarray(getattr(self, n)).astype(dtype)
                  for n in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights",
                            "hands_components", "hands_mean", "uv_coords")}
        return self.replace(**floats)

    def rest_joints(self, betas: np.ndarray | None = None) -> np.ndarray:
        """(16, 3) m: joints regressed from the shaped rest mesh (betas (10,) or None)."""
        v = self.v_template
        if betas is not None:
            v = v + self.shapedirs @ np.asarray(betas, dtype=np.float64)
        return self.J_regressor @ v

    def mirrored(self) -> "HandModel":
        """The other side: mirror x, as MANO's left hand mirrors the right one.

        Vertices and shape blend shapes negate x; faces (and UV faces) reverse
        their winding so normals still point outwards; pose correctives are
        conjugated so that ``mirror_axis_angle(pose)`` on the mirrored model
        gives the mirror image of ``pose`` on this one; the PCA basis and mean
        become ``mirror_axis_angle`` of themselves.
        """
        m = np.array([-1.0, 1.0, 1.0])
        posedirs = self.posedirs.reshape(self.num_vertices, 3, -1, 3, 3)
        posedirs = posedirs * m[None, :, None, None, None] * m[None, None, None, :, None] \
            * m[None, None, None, None, :]
        return self.replace(
            side="left" if self.side == "right" else "right",
            v_template=self.v_template * m,
            shapedirs=self.shapedirs * m[None, :, None],
            posedirs=posedirs.reshape(self.posedirs.shape),
            faces=self.faces[:, ::-1],
            uv_faces=self.uv_faces[:, ::-1],
            hands_components=mirror_axis_angle(self.hands_components),
            hands_mean=mirror_axis_angle(self.hands_mean),
        )


def mirror_axis_angle(pose: np.ndarray) -> np.ndarray:
    """Mirror axis-angle rotations across the x = 0 plane: (ax, ay, az) -> (ax, -ay, -az).

    ``pose`` (..., 3k) rad, e.g. a 45-D articulation, a 48-D full pose or a
    (45, 45) matrix of PCA components (one per row). Works for numpy arrays and
    torch tensors. A left hand posed with ``mirror_axis_angle(p)`` is the mirror
    image of the right hand posed with ``p``.
    """
    n = pose.shape[-1]
    if n % 3:
        raise ValueError(f"pose last dimension must be a multiple of 3, got {n}")
    sign = np.tile(np.array([1.0, -1.0, -1.0]), n // 3)
    if hasattr(pose, "new_tensor"):
        return pose * pose.new_tensor(sign)
    return np.asarray(pose) * sign
