"""The public EgoPressure release's per-frame fields (FORMATS.md, "The public
release layout"), shared by the export (`egopressure.io.release`), the import
(`egopressure.io.release_import`) and every reader of the `shape` stage (the
annotation: docs/store-layout.md lists exactly the fields of the release's
`annotation.parquet`).

Release layout, one sequence `<participant>_<gesture>_<hand>`:

```
configs/<participant>/<sequence>.json          {"camera_calibrations": {"0".."7": ...}, "participant": {...}}
configs/<participant>/<sequence>_k4a/cam-<c>.k4a_calibration.json
data/<participant>/<sequence>/
    cam-<c>.color.parquet   frame (int64, from 1), image struct {bytes: JPEG, path: string}
    cam-<c>.depth.parquet   frame, depth struct {bytes: uint16 mm PNG (depth-sensor frame), path}
    cam-<c>.mask.parquet    frame, mask struct {bytes: uint8 PNG (0 / 255 hand), path}
    pressure.parquet        frame, force (105*185 float32 counts), pressure_map (224*224 float32,
                            normalised), pressure_map_range (2 float32, [min, max] counts)
    annotation.parquet      frame, has_annotation, hand_side, the MANO fields below, ego_R, ego_T
```

`frame` is the synchronised timeline frame + 1. A frame a camera dropped is an
absent row of that camera's shards; frames without annotation have null MANO
and pressure-map fields (`ego_R`, `ego_T`, `hand_side` are always present).
List columns are flat float32 lists in C order of the shapes below.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa

from egopressure.rig.pad import GRID_COLS, GRID_ROWS

NUM_VERTICES = 778
NUM_KEYPOINTS = 21
NUM_STATIC_VIEWS = 7
UV_SIZE = 224
"""Side of the release's UV pressure map, texels."""

ANNOTATION_FIELDS: dict[str, tuple[int, ...]] = {
    "vertices": (NUM_VERTICES, 3),
    "joint_position": (NUM_KEYPOINTS, 3),
    "betas": (10,),
    "full_pose": (48,),
    "transl": (3,),
    "normals": (NUM_VERTICES, 3),
    "displacement": (NUM_VERTICES,),
    "visible_vertices": (NUM_STATIC_VIEWS, NUM_VERTICES),
}
"""MANO fields of `annotation.parquet` (null where has_annotation is false),
per frame: vertices / joint_position / transl metres (world frame), betas,
full_pose (16 x 3 axis-angle, flat hand), normals unit vectors, displacement
metres along the normals, visible_vertices 0/1 per static view."""

EGO_FIELDS: dict[str, tuple[int, ...]] = {"ego_R": (3, 3), "ego_T": (3,)}
"""Always present: world -> head-mounted colour camera, metres."""

PRESSURE_FIELDS: dict[str, tuple[int, ...]] = {
    "force": (GRID_ROWS, GRID_COLS),
    "pressure_map": (UV_SIZE, UV_SIZE),
    "pressure_map_range": (2,),
}
"""`pressure.parquet`: force in raw counts (noise floor applied), the UV
pressure map normalised so that map x range[1] = counts; the map fields are
null on frames without annotation."""

IMAGE_KINDS: dict[str, str] = {"color": "image", "depth": "depth", "mask": "mask"}
"""Image shard kind -> the name of its struct column."""

IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
FLOAT_LIST = pa.list_(pa.float32())


def image_schema(kind: str) -> pa.Schema:
    return pa.schema([("frame", pa.int64()), (IMAGE_KINDS[kind], IMAGE_STRUCT)])


PRESSURE_SCHEMA = pa.schema([("frame", pa.int64())] + [(k, FLOAT_LIST) for k in PRESSURE_FIELDS])
ANNOTATION_SCHEMA = pa.schema(
    [("frame", pa.int64()), ("has_annotation", pa.bool_()), ("hand_side", pa.string())]
    + [(k, FLOAT_LIST) for k in ANNOTATION_FIELDS] + [(k, FLOAT_LIST) for k in EGO_FIELDS])


def shard_name(token: str, kind: str) -> str:
    """`cam-<token>.<kind>.parquet` (token d, 1..7; kind color, depth, mask)."""
    return f"cam-{token}.{kind}.parquet"


def sequence_name(participant: str, gesture: str, hand_side: str) -> str:
    """`<participant>_<gesture>_<hand>`, e.g. p_001_press_palm_low_x5_right."""
    return f"{participant}_{gesture}_{hand_side}"


def split_sequence_name(name: str) -> tuple[str, str, str]:
    """`p_001_press_palm_low_right` -> ("p_001", "press_palm_low", "right")."""
    parts = name.split("_")
    if len(parts) < 4 or parts[-1] not in ("left", "right"):
        raise ValueError(f"sequence name {name!r}: expected <participant>_<gesture>_<left|right> "
                         f"with a participant like p_001")
    return "_".join(parts[:2]), "_".join(parts[2:-1]), parts[-1]


@dataclass
class ShapeAnnotation:
    """The `shape` stage's arrays (the annotation), all in memory. T timeline
    frames; NaN where `has_annotation` is false.

    - `has_annotation` (T,) bool; `hand_side` "left" / "right";
    - `vertices` (T, 778, 3), `joint_position` (T, 21, 3), `transl` (T, 3) metres, world frame;
    - `betas` (T, 10); `full_pose` (T, 48) rad; `normals` (T, 778, 3); `displacement` (T, 778) m;
    - `visible_vertices` (T, 7, 778) bool;
    - `pressure_map` (T, 224, 224) float32 normalised, `pressure_map_range` (T, 2) counts.
    - `attrs`: the stage file's extra attributes (e.g. `annotation_source`).
    """

    has_annotation: np.ndarray
    hand_side: str
    vertices: np.ndarray
    joint_position: np.ndarray
    betas: np.ndarray
    full_pose: np.ndarray
    transl: np.ndarray
    normals: np.ndarray
    displacement: np.ndarray
    visible_vertices: np.ndarray
    pressure_map: np.ndarray
    pressure_map_range: np.ndarray
    attrs: dict

    def __len__(self) -> int:
        return len(self.has_annotation)

    def uv_pressure_counts(self, t: int | slice | None = None) -> np.ndarray:
        """(224, 224) (or (T, 224, 224)) UV pressure in raw counts: map x range[1]."""
        sl = slice(None) if t is None else t
        m, r = self.pressure_map[sl], self.pressure_map_range[sl]
        return (m * r[..., 1, None, None]).astype(np.float32)

    def uv_pressure_kpa(self, t: int | slice | None = None) -> np.ndarray:
        """UV pressure in kPa (counts -> kPa with the sensor's cell pitch)."""
        from egopressure.rig.pad import counts_to_kpa

        return counts_to_kpa(self.uv_pressure_counts(t))


SHAPE_ARRAYS = tuple(ANNOTATION_FIELDS) + ("pressure_map", "pressure_map_range")


def read_shape_annotation(path: str | Path) -> ShapeAnnotation:
    """Read a `shape` stage file (docs/store-layout.md) into memory."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        missing = [k for k in ("has_annotation",) + SHAPE_ARRAYS if k not in f]
        if missing:
            raise KeyError(f"{path}: shape stage lacks dataset(s) {missing}")
        arrays = {k: f[k][()] for k in SHAPE_ARRAYS}
        side = f.attrs.get("hand_side", "")
        side = side.decode() if isinstance(side, bytes) else str(side)
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()
                 if isinstance(v, (str, bytes, int, float, np.integer, np.floating, np.bool_))}
        has = f["has_annotation"][()].astype(bool)
    return ShapeAnnotation(has_annotation=has, hand_side=side, attrs=attrs,
                           **{k: arrays[k] for k in SHAPE_ARRAYS})


def write_shape_annotation(h5: h5py.File, ann: ShapeAnnotation, losses: np.ndarray | None = None,
                           loss_names: list[str] | None = None) -> None:
    """Write the `shape` layout into an open (temporary) stage file."""
    from egopressure.io.store import write_array

    T = len(ann)
    for k, shape in ANNOTATION_FIELDS.items():
        a = np.asarray(getattr(ann, k))
        if a.shape != (T, *shape):
            raise ValueError(f"shape annotation: {k} must be {(T, *shape)}, got {a.shape}")
    h5.create_dataset("has_annotation", data=np.asarray(ann.has_annotation, bool))
    h5.attrs["hand_side"] = ann.hand_side
    for k in ANNOTATION_FIELDS:
        a = np.asarray(getattr(ann, k))
        a = a.astype(bool) if k == "visible_vertices" else a.astype(np.float64 if k == "transl" else np.float32)
        write_array(h5, k, a, chunk_frames=8)
    write_array(h5, "pressure_map", np.asarray(ann.pressure_map, np.float32), chunk_frames=8)
    h5.create_dataset("pressure_map_range", data=np.asarray(ann.pressure_map_range, np.float32))
    ds = h5.create_dataset("losses", data=np.zeros((T, 0), np.float32) if losses is None else losses)
    ds.attrs["loss_names"] = list(loss_names or [])
