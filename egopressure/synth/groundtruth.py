"""Ground truth of a simulated session, stored beside it in `<session>.groundtruth/`.

Never inside the raw layout (a real rig writes no ground truth). Layout:

```
<session>.groundtruth/
  participants.json      {"participants": [{id, betas (10), skin_rgb_linear (3), hands, age, height,
                          weight, gender, head_position_m, tissue_stiffness_factor}]}
  sim_config.json        the resolved SimConfig (canonical JSON)
  rendering_rig.json     the cameras and markers the images were rendered with, and the errors of the
                         rig files the session carries (`egopressure.synth.calibration_error`)
  <sequence>.h5          one file per sequence:

attrs: format "egopressure-synth-gt/1", sequence, participant, gesture, hand_side,
       is_calibration, repetitions, texture, trigger_origin_us, trigger_period_us,
       marker_on_index, marker_off_index, pad_sensor_delay_us, pad_clock_drift_ppm
timeline/                the ground-truth 30 Hz timeline: one row per trigger pulse k = 0..K-1
  trigger_index   (K,) int64
  os_time_us      (K,) int64     OS time of the pulse (= the head-mounted camera's exposure)
  pad_frame       (K,) int64     pad grid nearest to os_time_us + 8 ms (holds this moment's pressure)
  marker_lit      (K,) bool      markers lit in this exposure (every camera)
  contact         (K,) bool      the hand presses the sensing area (force > 0)
  force_n         (K,) float64   total force of grid_kpa, newtons
  penetration_m   (K,) float64   deepest penetration of the undeformed mesh below the pad, metres
  ego_R (K, 3, 3), ego_T (K, 3)  head-mounted camera, world -> colour, metres
mano/
  betas (10,), full_pose (K, 48) rad (flat hand), transl (K, 3) m
mesh/
  vertices (K, 778, 3) float32 m    the deformed surface = LBS + transl + displacement x normals
  displacement (K, 778) float32 m   along normals
  normals (K, 778, 3) float32        unit normals of the LBS mesh
  keypoints (K, 21, 3) float32 m     release order, of the undeformed LBS mesh
  faces (1538, 3) int64
surface/                 only when SimConfig.hand_surface = "fine" (attrs hand_surface "fine"; else "fitter"):
                         the rendered truth, `egopressure.synth.fine_hand`; `mesh/` then holds the
                         fitter's 778-vertex model at the same driving parameters (mano/), a stand-in
  vertices (K, Vf, 3) float32 m     the deformed fine surface (what every camera and the pad saw)
  displacement (K, Vf) float32 m    soft-tissue displacement along the fine normals
  keypoints (K, 21, 3) float32 m    release order: the fine hand's own joints, tips = its nail-tip vertices
                                    on the deformed surface
  faces (Ff, 3) int64
  nail_tip_ids (5,) int64           the nail-tip vertices (thumb, index, middle, ring, pinky)
pressure/
  grid_kpa (K, 105, 185) float32     true pad pressure at each pulse (noise free), kPa
  uv_kpa (K, 224, 224) float32       true pressure on the hand's UV map, kPa (row = (1 - v) * 224)
  pad_pressure_time_us (M,) int64    per pad grid: OS time its pressure was applied (stamp - 8 ms)
  pad_kpa (M, 105, 185) float32      per pad grid: the noise-free pressure it measures, kPa
cameras/<c>/                        c in d, 1..7; N rows aligned with cam-<c>/frames.csv
  trigger_index (N,) int64, os_exposure_us (N,) int64
  mask (N, H, ceil(W / 8)) uint8    hand mask, colour resolution, distorted, np.packbits(axis=2)
  markers_visible (N, 9) bool, markers_uv (N, 9, 2) float32  IR markers drawn (depth-sensor pixels)
  dropped (D,) int64                 trigger indices dropped after the start
  ego_R (N, 3, 3), ego_T (N, 3)      head-mounted camera only: its pose per file
  attrs: device_offset_us, n_dropped_start, mask_width, mask_height, clock_drift_ppm
```

`load_groundtruth(session_dir, sequence)` reads one sequence back.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

if TYPE_CHECKING:
    from egopressure.stages.contract import RawRef

GT_FORMAT = "egopressure-synth-gt/1"
_COMP = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


def groundtruth_dir(session_dir: str | os.PathLike) -> Path:
    """`<session>.groundtruth/` beside the session folder."""
    p = Path(session_dir)
    return p.with_name(p.name + ".groundtruth")


@dataclass
class CameraGroundTruth:
    """Ground truth of one camera's files (N rows aligned with frames.csv)."""

    token: str
    trigger_index: np.ndarray
    os_exposure_us: np.ndarray
    mask_packed: np.ndarray
    mask_width: int
    markers_visible: np.ndarray
    markers_uv: np.ndarray
    dropped: np.ndarray
    device_offset_us: int
    n_dropped_start: int
    ego_R: np.ndarray | None = None
    ego_T: np.ndarray | None = None

    def mask(self, row: int) -> np.ndarray:
        """(H, W) bool hand mask of file `row`."""
        return np.unpackbits(self.mask_packed[row], axis=1, count=self.mask_width).astype(bool)

    def row_of_trigger(self, k: int) -> int | None:
        """The file row holding trigger `k`, None if this camera has no such exposure."""
        i = int(np.searchsorted(self.trigger_index, k))
        return i if i < len(self.trigger_index) and self.trigger_index[i] == k else None


@dataclass
class SequenceGroundTruth:
    """Everything of one `<sequence>.h5` (see the module docstring for fields)."""

    attrs: dict
    timeline: dict[str, np.ndarray]
    mano: dict[str, np.ndarray]
    mesh: dict[str, np.ndarray]
    pressure: dict[str, np.ndarray]
    cameras: dict[str, CameraGroundTruth] = field(default_factory=dict)
    surface: dict[str, np.ndarray] = field(default_factory=dict)
    """The `surface/` group (the fine hand), empty when the fitter's own model was rendered."""

    @property
    def n_frames(self) -> int:
        return len(self.timeline["trigger_index"])

    @property
    def hand_surface(self) -> str:
        """"fine" or "fitter": which hand the session rendered."""
        return "fine" if self.surface else "fitter"

    def true_surface(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What evaluation measures against: (vertices (K, V, 3) m, faces (F, 3), keypoints (K, 21, 3) m) of
        the rendered hand: `surface/` when present (the fine hand; compare by nearest surface point and by
        keypoint), else `mesh/` (the fitter's model; vertex-to-vertex is valid)."""
        g = self.surface or self.mesh
        return g["vertices"], g["faces"], g["keypoints"]


def write_sequence_groundtruth(path: Path, attrs: dict, timeline: dict, mano: dict, mesh: dict, pressure: dict,
                               cameras: dict[str, dict], surface: dict | None = None) -> None:
    """Write one `<sequence>.h5` (atomically: to a temporary name, then renamed).
    `cameras[token]` holds the camera fields plus an "attrs" dict; `surface`
    the fine hand's group (None: the fitter's model was rendered)."""
    tmp = path.with_name(path.name + ".tmp")
    groups = [("timeline", timeline), ("mano", mano), ("mesh", mesh), ("pressure", pressure)]
    if surface:
        groups.append(("surface", surface))
    with h5py.File(tmp, "w", track_order=False) as f:
        for k, v in attrs.items():
            f.attrs[k] = v
        f.attrs["hand_surface"] = "fine" if surface else "fitter"
        for gname, group in groups:
            g = f.create_group(gname, track_order=False)
            for k, v in group.items():
                _dataset(g, k, np.asarray(v))
        cg = f.create_group("cameras")
        for token, cam in cameras.items():
            g = cg.create_group(token)
            for k, v in cam.items():
                if k == "attrs":
                    for ak, av in v.items():
                        g.attrs[ak] = av
                else:
                    _dataset(g, k, np.asarray(v))
    os.replace(tmp, path)


def _dataset(g: h5py.Group, name: str, a: np.ndarray) -> None:
    if a.size >= 1024:
        chunks = (1,) + a.shape[1:] if a.ndim >= 3 else True
        g.create_dataset(name, data=a, chunks=chunks, track_times=False, **_COMP)
    else:
        g.create_dataset(name, data=a, track_times=False)


def load_groundtruth(session_dir: str | os.PathLike, sequence: str) -> SequenceGroundTruth:
    """Read the ground truth of `sequence` of a simulated session (all arrays in memory)."""
    path = groundtruth_dir(session_dir) / f"{sequence}.h5"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no ground truth for sequence {sequence!r}")
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != GT_FORMAT:
            raise ValueError(f"{path}: format must be {GT_FORMAT!r}, got {f.attrs.get('format')!r}")
        attrs = {k: _py(v) for k, v in f.attrs.items()}
        groups = {g: {k: f[g][k][()] for k in f[g]} for g in ("timeline", "mano", "mesh", "pressure", "surface")
                  if g in f}
        cams = {}
        for token in f["cameras"]:
            g = f["cameras"][token]
            a = g.attrs
            cams[token] = CameraGroundTruth(
                token=token, trigger_index=g["trigger_index"][()], os_exposure_us=g["os_exposure_us"][()],
                mask_packed=g["mask"][()], mask_width=int(a["mask_width"]), markers_visible=g["markers_visible"][()],
                markers_uv=g["markers_uv"][()], dropped=g["dropped"][()], device_offset_us=int(a["device_offset_us"]),
                n_dropped_start=int(a["n_dropped_start"]),
                ego_R=g["ego_R"][()] if "ego_R" in g else None, ego_T=g["ego_T"][()] if "ego_T" in g else None)
    return SequenceGroundTruth(attrs, groups["timeline"], groups["mano"], groups["mesh"], groups["pressure"], cams,
                               groups.get("surface", {}))


def load_participants(session_dir: str | os.PathLike) -> list[dict]:
    """`participants.json` of a simulated session."""
    path = groundtruth_dir(session_dir) / "participants.json"
    return json.loads(path.read_text(encoding="utf-8"))["participants"]


def _py(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def groundtruth_ref(session_dir: str | os.PathLike, sequence: str) -> RawRef:
    """The ground-truth file of `sequence` as an upstream input (content-keyed)."""
    from egopressure.io.raw import hash_files
    from egopressure.stages.contract import RawRef

    gt = groundtruth_dir(session_dir)
    path = gt / f"{sequence}.h5"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no simulator ground truth for sequence {sequence!r}")
    return RawRef("synth-groundtruth", str(path), hash_files([path], gt), sequence)


__all__ = [
    "CameraGroundTruth", "GT_FORMAT", "SequenceGroundTruth", "groundtruth_dir", "groundtruth_ref", "load_groundtruth",
    "load_participants", "write_sequence_groundtruth",
]
