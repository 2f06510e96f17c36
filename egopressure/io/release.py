"""Export an annotated sequence to the public EgoPressure release layout
(FORMATS.md; field shapes in `egopressure.io.release_schema`).

`export_sequence` writes one sequence into a release root; the export stage
(`egopressure.stages.export.run_export`) calls it with its session's root
`<workspace>/<cfg.release_dir>/<session>/` (`release_root_for`):

```
configs/<participant>/<sequence>.json           camera_calibrations "0".."7" + participant block
configs/<participant>/<sequence>_k4a/cam-<c>.k4a_calibration.json
data/<participant>/<sequence>/cam-{d,1..7}.{color,depth,mask}.parquet, pressure.parquet, annotation.parquet
```

What goes where:

- `frame` = sync timeline frame + 1. A camera's shards hold a row for every
  timeline frame it recorded (sync's `camera_frame` >= 0); its JPEG bytes are
  copied unchanged from the ingest stage, depth is re-encoded as a lossless
  uint16 PNG (millimetres, depth-sensor frame, as recorded).
- Masks: the init stage's hand masks of the static views (`mask_source` =
  "init", when an init stage is given); otherwise, and always for the
  head-mounted camera (init segments static views only), the silhouette of the
  annotated mesh projected with the camera's (per-frame, for "d") pose and lens
  distortion, on frames with an annotation. Frames with neither have no mask row.
- `pressure.parquet`: sync's force grid in counts (noise floor applied); rows
  only for frames the pad covers (sync `pressure/valid`); the UV pressure map
  and its range from the annotation (null without one).
- `annotation.parquet`: one row per timeline frame; MANO fields null where
  `has_annotation` is false; `ego_R`, `ego_T` from head tracking (NaN where
  the camera was lost).

Writes are atomic per sequence: everything is written under
`<release>/.staging/<sequence>-<id>/`, then the data folder and the k4a folder
are moved into place and the sequence JSON is renamed in last, so a reader
that finds `configs/<p>/<sequence>.json` finds the complete sequence (the
previous export's JSON is taken away before its folders are replaced). The
stage file `export.h5` records the manifest (every file with its rows, bytes
and blake2b digest) in its `manifest_json` attribute; a rerun whose stage key
matches but whose files are gone or changed recomputes.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pydantic import Field

from egopressure.assets import AssetsConfig
from egopressure.configbase import ConfigBase
from egopressure.hand.loader import load_hand_model
from egopressure.io.frames import SequenceFrames
from egopressure.io.release_schema import (
    ANNOTATION_FIELDS,
    ANNOTATION_SCHEMA,
    IMAGE_KINDS,
    PRESSURE_SCHEMA,
    ShapeAnnotation,
    image_schema,
    sequence_name,
    shard_name,
)
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CAMERA_TOKENS, STATIC_TOKENS, CameraCalibration, project_points

STAGING_DIRNAME = ".staging"


class ReleaseFormatError(ValueError):
    """A release slice violates the layout; the message names the file (shard),
    the column and the frame."""


class ExportConfig(ConfigBase):
    """Export of annotated sequences to the public release layout."""

    release_dir: str = "release"
    """Release root: relative to the workspace root, or an absolute path."""
    row_group_frames: int = 8
    """Rows (frames) per parquet row group: small groups keep random access cheap."""
    compression: Literal["zstd", "snappy", "none"] = "zstd"
    """Parquet compression of the numeric shards (image shards hold JPEG/PNG bytes and are stored uncompressed)."""
    mask_source: Literal["init", "rendered"] = "init"
    """Static-view masks: the init stage's (when given) or the annotated mesh's silhouette."""
    assets: AssetsConfig = Field(default_factory=AssetsConfig)
    """The pipeline's `assets` section (its hand model's mesh topology draws the rendered masks): derived,
    set it at the top level."""
    png_compression: int = 3
    """PNG compression level (0-9) of depth and mask images (lossless either way)."""


@dataclass(frozen=True)
class ReleasePaths:
    """The three places one sequence occupies in a release root."""

    root: Path
    participant: str
    sequence: str

    @property
    def config_json(self) -> Path:
        return self.root / "configs" / self.participant / f"{self.sequence}.json"

    @property
    def k4a_dir(self) -> Path:
        return self.root / "configs" / self.participant / f"{self.sequence}_k4a"

    @property
    def data_dir(self) -> Path:
        return self.root / "data" / self.participant / self.sequence

    def k4a_json(self, token: str) -> Path:
        return self.k4a_dir / f"cam-{token}.k4a_calibration.json"

    def shard(self, name: str) -> Path:
        return self.data_dir / name

    def rebased(self, root: Path) -> "ReleasePaths":
        return ReleasePaths(Path(root), self.participant, self.sequence)


def hand_silhouette(vertices_world: np.ndarray, faces: np.ndarray, R: np.ndarray, T: np.ndarray,
                    calib: CameraCalibration) -> np.ndarray:
    """The mesh's silhouette in a colour camera, (H, W) uint8 0 / 255.

    vertices_world (V, 3) metres; (R, T) world -> colour; projection with the
    camera's lens distortion. Faces with a vertex behind the camera are skipped."""
    intr = calib.color
    out = np.zeros((intr.height, intr.width), np.uint8)
    if not np.isfinite(vertices_world).all() or not (np.isfinite(R).all() and np.isfinite(T).all()):
        return out
    z = vertices_world @ np.asarray(R).T[:, 2] + float(np.asarray(T)[2])
    uv = project_points(vertices_world, R, T, intr)
    ok = (z[faces] > 1e-3).all(axis=1)
    shift = 4
    tri = np.round(uv[faces[ok]] * (1 << shift)).astype(np.int32)
    if len(tri):
        cv2.fillPoly(out, list(tri), 255, lineType=cv2.LINE_8, shift=shift)
    return out


# -- the writer ------------------------------------------------------------------------------------


def export_sequence(frames: SequenceFrames, ann: ShapeAnnotation, release_root: str | os.PathLike,
                    cfg: ExportConfig | None = None, init_h5: h5py.File | None = None,
                    progress: Progress = NULL_PROGRESS) -> dict:
    """Write one sequence into `release_root` atomically; returns its manifest
    {release_root, participant, sequence, frames, annotated_frames, files: {relative path: {rows, bytes,
    blake2b}}, masks: {token: source}}."""
    cfg = cfg or ExportConfig()
    meta = frames.meta
    T = len(frames)
    if len(ann) != T:
        raise ValueError(f"sequence {meta.name!r}: shape stage has {len(ann)} frames, the sync timeline {T}")
    participant = meta.participant_id
    name = sequence_name(participant, meta.gesture, meta.hand_side)
    if name != meta.name:
        raise ValueError(f"sequence {meta.name!r}: release names are <participant>_<gesture>_<hand>, which gives "
                         f"{name!r} for participant {participant!r}, gesture {meta.gesture!r}, hand {meta.hand_side!r}")
    root = Path(release_root)
    final = ReleasePaths(root, participant, name)
    staging = root / STAGING_DIRNAME / f"{name}-{uuid.uuid4().hex[:12]}"
    paths = final.rebased(staging)
    try:
        paths.data_dir.mkdir(parents=True)
        paths.k4a_dir.mkdir(parents=True)
        files: dict[str, dict] = {}
        mask_sources = _write_sequence(frames, ann, paths, cfg, init_h5, files, progress)
        block = _participant_block(meta, name)
        cfg_json = {"camera_calibrations": frames.calibration.to_release_json(), "participant": block}
        for t in CAMERA_TOKENS:
            _write_json(paths.k4a_json(t), frames.calibration[t].to_k4a_json())
            files[_rel(final, final.k4a_json(t))] = _file_info(paths.k4a_json(t), None)
        _write_json(paths.config_json, cfg_json)
        files[_rel(final, final.config_json)] = _file_info(paths.config_json, None)
        _publish(paths, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        with contextlib.suppress(OSError):
            (root / STAGING_DIRNAME).rmdir()
    return {"release_root": str(root), "participant": participant, "sequence": name, "frames": T,
            "annotated_frames": int(np.asarray(ann.has_annotation).sum()), "files": files, "masks": mask_sources,
            "format": "egopressure-release/1"}


def _participant_block(meta, name: str) -> dict:
    p = dict(meta.participant)
    block = {k: p.get(k) for k in ("id", "age", "height", "weight", "gender", "hand_side", "exposure", "light_tubes")}
    block.update({k: v for k, v in p.items() if k not in block})
    block["hand_side"] = meta.hand_side
    block["sequence_name"] = name
    return block


def _rel(final: ReleasePaths, p: Path) -> str:
    return p.relative_to(final.root).as_posix()


def _file_info(path: Path, rows: int | None) -> dict:
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    info = {"bytes": path.stat().st_size, "blake2b": h.hexdigest()}
    if rows is not None:
        info["rows"] = int(rows)
    return info


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")


def _publish(staged: ReleasePaths, final: ReleasePaths) -> None:
    """Move the staged sequence into place: the old JSON away first, the
    folders next, the new JSON last (the reader's commit marker)."""
    final.config_json.parent.mkdir(parents=True, exist_ok=True)
    final.data_dir.parent.mkdir(parents=True, exist_ok=True)
    trash = staged.root / "old"
    trash.mkdir()
    if final.config_json.exists():
        os.replace(final.config_json, trash / "config.json")
    for src, dst, tag in ((staged.data_dir, final.data_dir, "data"), (staged.k4a_dir, final.k4a_dir, "k4a")):
        if dst.exists():
            os.replace(dst, trash / tag)
        os.replace(src, dst)
    os.replace(staged.config_json, final.config_json)
    _fsync_dir(final.config_json.parent)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class _ShardWriter:
    """Parquet writer that flushes one row group every `rows_per_group` rows."""

    def __init__(self, path: Path, schema: pa.Schema, rows_per_group: int, compression: str):
        self.path, self.schema, self.n = path, schema, max(1, int(rows_per_group))
        self.writer = pq.ParquetWriter(path, schema, compression=None if compression == "none" else compression,
                                       write_statistics=["frame"])
        self.rows: list[dict] = []
        self.count = 0

    def add(self, row: dict) -> None:
        self.rows.append(row)
        if len(self.rows) >= self.n:
            self.flush()

    def flush(self) -> None:
        if self.rows:
            self.writer.write_table(pa.Table.from_pylist(self.rows, schema=self.schema), row_group_size=self.n)
            self.count += len(self.rows)
            self.rows = []

    def close(self) -> int:
        self.flush()
        self.writer.close()
        return self.count


def _flat(a) -> list[float] | None:
    if a is None:
        return None
    return np.asarray(a, dtype=np.float32).reshape(-1).tolist()


def _write_sequence(frames: SequenceFrames, ann: ShapeAnnotation, paths: ReleasePaths, cfg: ExportConfig,
                    init_h5: h5py.File | None, files: dict, progress: Progress) -> dict[str, str]:
    T = len(frames)
    name = paths.sequence
    has = np.asarray(ann.has_annotation, bool)
    png = [cv2.IMWRITE_PNG_COMPRESSION, int(cfg.png_compression)]
    faces = np.asarray(load_hand_model(cfg.assets.hand_model, ann.hand_side or frames.meta.hand_side).faces, np.int64)
    mask_sources: dict[str, str] = {}

    def rel(p: Path) -> str:
        return f"data/{paths.participant}/{name}/{p.name}"

    for ci, token in enumerate(CAMERA_TOKENS):
        writers = {kind: _ShardWriter(paths.shard(shard_name(token, kind)), image_schema(kind), cfg.row_group_frames,
                                      "none") for kind in IMAGE_KINDS}
        use_init = (init_h5 is not None and token in STATIC_TOKENS and "masks" in init_h5)
        mask_sources[token] = "init" if use_init else "rendered-annotation"
        calib = frames.calibration[token]
        for t in range(T):
            if not frames.has(t, token):
                continue
            frame = t + 1
            stem = f"{name}/cam-{token}"
            jpg = frames.color_jpeg(t, token)
            writers["color"].add({"frame": frame, "image": {"bytes": jpg, "path": f"{stem}/color/{frame:06d}.jpg"}})
            depth = frames.depth(t, token)
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(depth, np.uint16), png)
            if not ok:
                raise ValueError(f"sequence {name!r}: camera {token!r} frame {frame}: depth PNG encoding failed")
            writers["depth"].add({"frame": frame, "depth": {"bytes": buf.tobytes(),
                                                            "path": f"{stem}/depth/{frame:06d}.png"}})
            mask = None
            if use_init:
                mask = (np.asarray(init_h5["masks"][t, STATIC_TOKENS.index(token)]) > 0).astype(np.uint8) * 255
            elif has[t]:
                R, Tv = frames.pose(t, token)
                mask = hand_silhouette(ann.vertices[t].astype(np.float64), faces, R, Tv, calib)
            if mask is not None:
                ok, buf = cv2.imencode(".png", mask, png)
                writers["mask"].add({"frame": frame, "mask": {"bytes": buf.tobytes(),
                                                              "path": f"{stem}/mask/{frame:06d}.png"}})
        for kind, w in writers.items():
            rows = w.close()
            files[rel(w.path)] = _file_info(w.path, rows)
        progress.advance("export cameras", ci + 1, len(CAMERA_TOKENS))

    # pressure.parquet
    counts = frames.pressure_counts()
    valid = np.isfinite(counts).all(axis=(1, 2))
    w = _ShardWriter(paths.shard("pressure.parquet"), PRESSURE_SCHEMA, cfg.row_group_frames, cfg.compression)
    for t in range(T):
        if not valid[t]:
            continue
        w.add({"frame": t + 1, "force": _flat(counts[t]),
               "pressure_map": _flat(ann.pressure_map[t]) if has[t] else None,
               "pressure_map_range": _flat(ann.pressure_map_range[t]) if has[t] else None})
    files[rel(w.path)] = _file_info(w.path, w.close())

    # annotation.parquet
    ego_R, ego_T = frames.ego_R, frames.ego_T
    w = _ShardWriter(paths.shard("annotation.parquet"), ANNOTATION_SCHEMA, cfg.row_group_frames, cfg.compression)
    side = ann.hand_side or frames.meta.hand_side
    for t in range(T):
        row = {"frame": t + 1, "has_annotation": bool(has[t]), "hand_side": side}
        for k in ANNOTATION_FIELDS:
            row[k] = _flat(getattr(ann, k)[t]) if has[t] else None
        row["ego_R"], row["ego_T"] = _flat(ego_R[t]), _flat(ego_T[t])
        w.add(row)
    files[rel(w.path)] = _file_info(w.path, w.close())
    return mask_sources


__all__ = ["ExportConfig", "ReleaseFormatError", "ReleasePaths", "export_sequence", "hand_silhouette"]
