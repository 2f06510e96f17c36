"""The public release layout as a second input format: read and validate a
downloaded slice (`open_release_sequence`) and turn a sequence into a store
(`import_release_sequence`) that the QA, export and training flows read
unchanged.

The release is already synchronised and carries the head-mounted camera's
poses, so sync and head tracking are not run: the import publishes the store's
`ingest`, `sync`, `tracking` and `shape` files from the release's data in
their documented layouts (docs/store-layout.md):

- `ingest`: per camera the JPEG bytes (unchanged) and the depth frames
  (uint16 mm, depth-sensor frame) of the frames the camera has, plus
  `cameras/<c>/release_frame` (N,) and `cameras/<c>/mask` (N,) vlen PNG bytes
  of the release's hand masks (empty where a frame has none), so the init
  stage can take them instead of segmenting. The calibration comes from the
  sequence JSON and the k4a blobs (the depth intrinsics: depth -> colour
  registration, `egopressure.rig.registration`, works as on recorded data).
  The release carries no IR images, no device timestamps, no marker layout
  and no marker log: there is no `ir` dataset, `device_timestamp_us` is the
  nominal (frame - 1) x trigger period, `markers_json` and `marker_log_json`
  are JSON null (only sync and tracking read them, and they are skipped).
- `sync`: the timeline is the release's frames (timeline frame t = frame - 1,
  nominal OS time (frame - 1) x trigger period); pressure from
  `pressure.parquet` (NaN and `valid` false on frames without a row).
- `tracking`: `ego_R`, `ego_T` from `annotation.parquet` (status 0 where
  finite, 2 = lost where NaN; no reprojection error, -1 markers).
- `shape`: the annotation (`egopressure.io.release_schema`), with attribute
  `annotation_source = "release"`.

Every check names the shard (file), the column and the frame.
"""

from __future__ import annotations

import json
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from egopressure.configbase import ConfigBase
from egopressure.io.raw import hash_files
from egopressure.io.release import ReleaseFormatError, ReleasePaths
from egopressure.io.release_schema import (
    ANNOTATION_FIELDS,
    EGO_FIELDS,
    IMAGE_KINDS,
    PRESSURE_FIELDS,
    ShapeAnnotation,
    shard_name,
    split_sequence_name,
    write_shape_annotation,
)
from egopressure.io.store import (SequenceStore, StageWriter, Workspace, check_name, sequence_id, write_array,
                                  write_bytes_list)
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import CAMERA_TOKENS, RigCalibration
from egopressure.rig.pad import counts_to_kpa
from egopressure.rig.timing import RigTiming
from egopressure.stages.contract import RawRef, StageDef, StageResult

INGEST_STAGE = StageDef("ingest", code=__name__, version="release-1")
SYNC_STAGE = StageDef("sync", code=__name__, version="release-1")
TRACKING_STAGE = StageDef("tracking", code=__name__, version="release-1")
SHAPE_STAGE = StageDef("shape", code=__name__, version="release-1")


class ImportConfig(ConfigBase):
    """Import of a release sequence into a store."""

    require: tuple[str, ...] = ("color", "depth", "mask")
    """Image shard kinds every camera must have (color is always required)."""
    workers: int = 2
    """Threads decoding images for validation."""
    compression: str = "lzf"
    """HDF5 filter of the depth frames."""


@dataclass
class ImageIndex:
    """One image shard's frames: `frames` (N,) int64 sorted ascending."""

    path: Path
    column: str
    frames: np.ndarray


@dataclass
class ReleaseSequence:
    """A validated release sequence. Numeric shards are in memory, images are
    read on demand (`images`, `image`).

    - `calibration`: the rig (depth intrinsics from the k4a blobs when present);
    - `participant` block, `gesture`, `hand_side`, `repetition`;
    - `n_frames` T (annotation rows = timeline frames 1..T);
    - `annotation`: has_annotation (T,) bool, the MANO fields (T, ...) NaN
      where not annotated, ego_R (T, 3, 3), ego_T (T, 3);
    - `pressure`: force (T, 105, 185) counts, pressure_map (T, 224, 224),
      pressure_map_range (T, 2) (NaN where missing), valid (T,) (a row exists);
    - `shards`: token -> kind -> `ImageIndex` (kinds that exist).
    """

    paths: ReleasePaths
    config: dict
    calibration: RigCalibration
    k4a: dict[str, dict] | None
    participant: dict
    gesture: str
    hand_side: str
    repetition: int
    n_frames: int
    annotation: dict[str, np.ndarray]
    pressure: dict[str, np.ndarray]
    shards: dict[str, dict[str, ImageIndex]] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.paths.sequence

    def files(self) -> list[Path]:
        """Every file of the sequence (config, k4a blobs, shards)."""
        out = [self.paths.config_json]
        if self.paths.k4a_dir.is_dir():
            out += sorted(self.paths.k4a_dir.glob("*.json"))
        out += sorted(self.paths.data_dir.glob("*.parquet"))
        return out

    def content_key(self) -> str:
        """Hash of the sequence's files (names + bytes)."""
        return hash_files(self.files(), self.paths.root)

    def images(self, token: str, kind: str):
        """Yield (frame, encoded bytes) of one image shard in frame order, one row group at a time."""
        idx = self.shards[token][kind]
        pf = pq.ParquetFile(idx.path)
        for g in range(pf.num_row_groups):
            tab = pf.read_row_group(g, columns=["frame", idx.column])
            frames = tab.column("frame").to_numpy()
            data = tab.column(idx.column).combine_chunks().field("bytes").to_pylist()
            order = np.argsort(frames, kind="stable")
            for i in order:
                if data[i] is None:
                    raise ReleaseFormatError(f"{idx.path}: column {idx.column!r}.bytes, frame {int(frames[i])}: "
                                             f"null image bytes")
                yield int(frames[i]), data[i]

    def image(self, token: str, kind: str, frame: int) -> bytes | None:
        """Random access to one image (reads one row group, found from the frame statistics)."""
        idx = self.shards[token][kind]
        pf = pq.ParquetFile(idx.path)
        md = pf.metadata
        col = pf.schema_arrow.get_field_index("frame")
        for g in range(md.num_row_groups):
            st = md.row_group(g).column(col).statistics
            if st is not None and st.has_min_max and not (st.min <= frame <= st.max):
                continue
            tab = pf.read_row_group(g, columns=["frame", idx.column])
            hit = np.flatnonzero(tab.column("frame").to_numpy() == frame)
            if len(hit):
                return tab.column(idx.column).combine_chunks().field("bytes")[int(hit[0])].as_py()
        return None


def list_release_sequences(root: str | os.PathLike) -> list[tuple[str, str]]:
    """(participant, sequence) of every complete sequence (a sequence JSON) under `root`."""
    root = Path(root)
    out = []
    for p in sorted((root / "configs").glob("*/*.json")):
        out.append((p.parent.name, p.stem))
    return out


def open_release_sequence(root: str | os.PathLike, sequence: str, cfg: ImportConfig | None = None
                          ) -> ReleaseSequence:
    """Read and validate one sequence of a release slice (see the module docstring)."""
    cfg = cfg or ImportConfig()
    participant, gesture, side = _parse_name(sequence)
    paths = ReleasePaths(Path(root), participant, sequence)
    cfg_json = _read_json(paths.config_json, "sequence config (absent, or the export did not finish)")
    for k in ("camera_calibrations", "participant"):
        if k not in cfg_json:
            raise ReleaseFormatError(f"{paths.config_json}: field {k!r} is missing")
    k4a = None
    if paths.k4a_dir.is_dir():
        k4a = {t: _read_json(paths.k4a_json(t), "k4a calibration") for t in CAMERA_TOKENS}
    try:
        calibration = RigCalibration.from_release_json(cfg_json["camera_calibrations"], k4a)
    except ValueError as exc:
        raise ReleaseFormatError(f"{paths.config_json}: {exc}") from None
    block = dict(cfg_json["participant"])
    if str(block.get("id", participant)) != participant:
        raise ReleaseFormatError(f"{paths.config_json}: participant.id {block.get('id')!r} does not match the "
                                 f"sequence name {sequence!r}")
    if not paths.data_dir.is_dir():
        raise ReleaseFormatError(f"{paths.data_dir}: data folder of sequence {sequence!r} is missing")
    annotation, T = _read_annotation(paths.shard("annotation.parquet"), side)
    pressure = _read_pressure(paths.shard("pressure.parquet"), T, annotation["has_annotation"])
    shards: dict[str, dict[str, ImageIndex]] = {}
    required = set(cfg.require) | {"color"}
    for token in CAMERA_TOKENS:
        shards[token] = {}
        for kind, column in IMAGE_KINDS.items():
            p = paths.shard(shard_name(token, kind))
            if not p.is_file():
                if kind in required:
                    raise ReleaseFormatError(f"{p}: shard missing (camera {token!r}, {kind})")
                continue
            shards[token][kind] = ImageIndex(p, column, _frame_column(p, [column], T))
        color = shards[token]["color"].frames
        if "depth" in shards[token]:
            _same_frames(shards[token]["depth"], color, shards[token]["color"].path)
        if "mask" in shards[token]:
            extra = np.setdiff1d(shards[token]["mask"].frames, color)
            if len(extra):
                raise ReleaseFormatError(f"{shards[token]['mask'].path}: column 'frame', frame {int(extra[0])}: "
                                         f"a mask row without a colour row in {shard_name(token, 'color')}")
    m = re.search(r"_x(\d+)$", gesture)
    return ReleaseSequence(paths, cfg_json, calibration, k4a, block, gesture, side, int(m.group(1)) if m else 1, T,
                           annotation, pressure, shards)


def _parse_name(sequence: str) -> tuple[str, str, str]:
    try:
        return split_sequence_name(sequence)
    except ValueError as exc:
        raise ReleaseFormatError(str(exc)) from None


def _read_json(path: Path, what: str) -> dict:
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ReleaseFormatError(f"{path}: {what} missing") from None
    except json.JSONDecodeError as exc:
        raise ReleaseFormatError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(d, dict):
        raise ReleaseFormatError(f"{path}: expected a JSON object")
    return d


def _read_table(path: Path, columns: list[str]) -> pa.Table:
    if not path.is_file():
        raise ReleaseFormatError(f"{path}: shard missing")
    try:
        schema = pq.read_schema(path)
    except Exception as exc:  # noqa: BLE001 - re-raised with the file named
        raise ReleaseFormatError(f"{path}: not a readable parquet file ({exc})") from None
    for c in ["frame"] + columns:
        if c not in schema.names:
            raise ReleaseFormatError(f"{path}: column {c!r} is missing (columns: {', '.join(schema.names)})")
    return pq.read_table(path, columns=["frame"] + columns)


def _check_frames(path: Path, frames: np.ndarray, n_frames: int | None) -> None:
    if len(frames) == 0:
        return
    if frames.min() < 1:
        raise ReleaseFormatError(f"{path}: column 'frame', frame {int(frames.min())}: frames start at 1")
    uniq, counts = np.unique(frames, return_counts=True)
    if (counts > 1).any():
        f = int(uniq[np.argmax(counts > 1)])
        raise ReleaseFormatError(f"{path}: column 'frame', frame {f}: appears {int(counts.max())} times")
    if n_frames is not None and frames.max() > n_frames:
        raise ReleaseFormatError(f"{path}: column 'frame', frame {int(frames.max())}: beyond the "
                                 f"{n_frames} frames of annotation.parquet")


def _frame_column(path: Path, columns: list[str], n_frames: int) -> np.ndarray:
    tab = _read_table(path, columns[:0])
    col = tab.column("frame")
    if col.null_count:
        raise ReleaseFormatError(f"{path}: column 'frame': {col.null_count} null frame number(s)")
    frames = col.to_numpy().astype(np.int64)
    _check_frames(path, frames, n_frames)
    return np.sort(frames)


def _same_frames(idx: ImageIndex, color: np.ndarray, color_path: Path) -> None:
    a, b = np.setdiff1d(idx.frames, color), np.setdiff1d(color, idx.frames)
    if len(a):
        raise ReleaseFormatError(f"{idx.path}: column 'frame', frame {int(a[0])}: no colour row in {color_path.name}")
    if len(b):
        raise ReleaseFormatError(f"{idx.path}: column 'frame', frame {int(b[0])}: colour row in {color_path.name} "
                                 f"but no {idx.column} row")


def _list_column(path: Path, tab: pa.Table, name: str, shape: tuple[int, ...], frames: np.ndarray,
                 nullable: np.ndarray | None) -> np.ndarray:
    """(rows, *shape) float32 from a flat list column; NaN in rows that are null
    (allowed only where `nullable` is true)."""
    col = tab.column(name).combine_chunks()
    if not (pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type)):
        raise ReleaseFormatError(f"{path}: column {name!r} must be a list of floats, got {col.type}")
    n = int(np.prod(shape))
    nulls = col.is_null().to_numpy(zero_copy_only=False)
    if nulls.any():
        bad = nulls & ~(nullable if nullable is not None else np.zeros_like(nulls))
        if bad.any():
            raise ReleaseFormatError(f"{path}: column {name!r}, frame {int(frames[np.argmax(bad)])}: null value "
                                     f"(only allowed on frames without annotation)")
    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    lengths = np.where(nulls, n, lengths)
    wrong = lengths != n
    if wrong.any():
        i = int(np.argmax(wrong))
        raise ReleaseFormatError(f"{path}: column {name!r}, frame {int(frames[i])}: {int(lengths[i])} values, "
                                 f"expected {n} ({' x '.join(map(str, shape))})")
    out = np.full((len(frames), n), np.nan, np.float32)
    if (~nulls).any():
        values = pc.list_flatten(col).to_numpy(zero_copy_only=False).astype(np.float32)
        out[~nulls] = values.reshape(-1, n)
    return out.reshape(len(frames), *shape)


def _read_annotation(path: Path, side: str) -> tuple[dict[str, np.ndarray], int]:
    cols = ["has_annotation", "hand_side", *ANNOTATION_FIELDS, *EGO_FIELDS]
    tab = _read_table(path, cols)
    frames = tab.column("frame").to_numpy(zero_copy_only=False).astype(np.int64)
    _check_frames(path, frames, None)
    order = np.argsort(frames)
    tab, frames = tab.take(pa.array(order)), frames[order]
    T = len(frames)
    if T == 0:
        raise ReleaseFormatError(f"{path}: no rows (one row per timeline frame expected)")
    gaps = np.flatnonzero(frames != np.arange(1, T + 1))
    if len(gaps):
        raise ReleaseFormatError(f"{path}: column 'frame', frame {int(gaps[0]) + 1}: missing (annotation.parquet "
                                 f"has one row per timeline frame, 1..{int(frames.max())})")
    has_col = tab.column("has_annotation")
    if has_col.null_count:
        i = int(np.argmax(has_col.is_null().to_numpy(zero_copy_only=False)))
        raise ReleaseFormatError(f"{path}: column 'has_annotation', frame {int(frames[i])}: null")
    has = has_col.to_numpy(zero_copy_only=False).astype(bool)
    sides = tab.column("hand_side").to_pylist()
    for f, s in zip(frames, sides):
        if s != side:
            raise ReleaseFormatError(f"{path}: column 'hand_side', frame {int(f)}: {s!r}, the sequence name says "
                                     f"{side!r}")
    out = {"has_annotation": has, "frame": frames}
    for k, shape in ANNOTATION_FIELDS.items():
        out[k] = _list_column(path, tab, k, shape, frames, ~has)
    for k, shape in EGO_FIELDS.items():
        out[k] = _list_column(path, tab, k, shape, frames, None)
    return out, T


def _read_pressure(path: Path, T: int, has: np.ndarray) -> dict[str, np.ndarray]:
    tab = _read_table(path, list(PRESSURE_FIELDS))
    frames = tab.column("frame").to_numpy(zero_copy_only=False).astype(np.int64)
    _check_frames(path, frames, T)
    nullable = ~has[frames - 1]
    out = {"valid": np.zeros(T, bool)}
    out["valid"][frames - 1] = True
    for k, shape in PRESSURE_FIELDS.items():
        vals = _list_column(path, tab, k, shape, frames, None if k == "force" else nullable)
        full = np.full((T, *shape), np.nan, np.float32)
        full[frames - 1] = vals
        out[k] = full
    return out


# -- import into a store -----------------------------------------------------------------------------


def release_session_name(root: str | os.PathLike) -> str:
    """The session a release root imports as by default: its folder's name."""
    return check_name("session", Path(root).resolve().name)


def import_release_sequence(root: str | os.PathLike, sequence: str, target: Workspace | SequenceStore,
                            cfg: ImportConfig | None = None, progress: Progress = NULL_PROGRESS,
                            session: str | None = None) -> dict[str, StageResult]:
    """Publish `ingest`, `sync`, `tracking` and `shape` of a release sequence
    into a store (a `Workspace`'s store, as `<session>/<sequence>`, or a given
    `SequenceStore`). `session` defaults to the release root's folder name (an
    exported session's root is `release/<session>/`, so a round trip keeps its
    name). Keys are content keys of the release files, so importing unchanged
    files again publishes nothing. Returns {stage: StageResult}."""
    cfg = cfg or ImportConfig()
    rel = open_release_sequence(root, sequence, cfg)
    if isinstance(target, Workspace):
        store = target.sequence(sequence_id(session or release_session_name(root), sequence))
    else:
        store = target
    raw = RawRef("release-sequence", str(rel.paths.data_dir), rel.content_key(), sequence)
    timing = RigTiming()
    period = int(timing.trigger_period_us)
    T = rel.n_frames
    results: dict[str, StageResult] = {}

    def ingest(out: StageWriter) -> None:
        _write_ingest(rel, out, cfg, period, progress)

    results["ingest"] = INGEST_STAGE.run(store, {"raw": raw}, cfg, ingest)

    def sync(out: StageWriter) -> None:
        f = out.h5
        os_us = np.arange(T, dtype=np.int64) * period
        tl = f.create_group("timeline")
        tl.create_dataset("os_timestamp_us", data=os_us)
        tl.create_dataset("trigger_index", data=np.arange(T, dtype=np.int64))
        cam = np.full((T, len(CAMERA_TOKENS)), -1, np.int64)
        for ci, t in enumerate(CAMERA_TOKENS):
            fr = rel.shards[t]["color"].frames
            cam[fr - 1, ci] = np.arange(len(fr))
        tl.create_dataset("camera_frame", data=cam)
        tl.create_dataset("camera_timestamp_us", data=np.repeat(os_us[:, None], len(CAMERA_TOKENS), 1))
        p = f.create_group("pressure")
        counts = rel.pressure["force"]
        valid = rel.pressure["valid"]
        write_array(p, "force_counts", counts, chunk_frames=8)
        write_array(p, "kpa", counts_to_kpa(counts), chunk_frames=8)
        p.create_dataset("valid", data=valid)
        idx = np.where(valid, np.arange(T), -1)
        p.create_dataset("pad_frame", data=np.stack([idx, idx], 1).astype(np.int64))
        p.create_dataset("pad_weight", data=np.stack([valid.astype(np.float32), np.zeros(T, np.float32)], 1))
        report = {"source": "release", "release_root": str(rel.paths.root), "timeline_frames": T,
                  "note": "the release is synchronised: timeline frame t = release frame t + 1, nominal OS time"}
        f.attrs["report_json"] = json.dumps(report)
        out.metrics["timeline_frames"] = T
        out.metrics["frames_without_pressure"] = int((~valid).sum())
        out.summary["report"] = report

    results["sync"] = SYNC_STAGE.run(store, {"ingest": results["ingest"].ref}, cfg, sync)

    def tracking(out: StageWriter) -> None:
        R = rel.annotation["ego_R"].astype(np.float64)
        Tv = rel.annotation["ego_T"].astype(np.float64)
        ok = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(Tv).all(axis=1)
        f = out.h5
        f.create_dataset("ego_R", data=R)
        f.create_dataset("ego_T", data=Tv)
        f.create_dataset("reprojection_error_px", data=np.full(T, np.nan, np.float32))
        f.create_dataset("status", data=np.where(ok, 0, 2).astype(np.uint8))
        f.create_dataset("n_markers", data=np.full(T, -1, np.int16))
        f.attrs["source"] = "release"
        out.metrics["tracked_share"] = float(ok.mean())
        out.metrics["lost_frames"] = int((~ok).sum())

    results["tracking"] = TRACKING_STAGE.run(store, {"ingest": results["ingest"].ref, "sync": results["sync"].ref},
                                             cfg, tracking)

    def shape(out: StageWriter) -> None:
        a = rel.annotation
        ann = ShapeAnnotation(
            has_annotation=a["has_annotation"], hand_side=rel.hand_side,
            **{k: a[k] for k in ANNOTATION_FIELDS if k != "visible_vertices"},
            visible_vertices=np.nan_to_num(a["visible_vertices"]) > 0.5,
            pressure_map=rel.pressure["pressure_map"], pressure_map_range=rel.pressure["pressure_map_range"],
            attrs={})
        write_shape_annotation(out.h5, ann)
        out.h5.attrs["annotation_source"] = "release"
        out.h5.attrs["release_root"] = str(rel.paths.root)
        out.metrics["annotated_frames"] = int(a["has_annotation"].sum())
        out.metrics["frames"] = T

    results["shape"] = SHAPE_STAGE.run(store, {"ingest": results["ingest"].ref, "sync": results["sync"].ref,
                                               "tracking": results["tracking"].ref}, cfg, shape)
    return results


def _write_ingest(rel: ReleaseSequence, out: StageWriter, cfg: ImportConfig, period: int,
                  progress: Progress) -> None:
    f = out.h5
    calib = rel.calibration
    meta = {"name": rel.name, "participant": rel.participant, "gesture": rel.gesture, "hand_side": rel.hand_side,
            "repetition": rel.repetition, "is_calibration": rel.gesture == "calibration_routine"}
    f.attrs["session"] = f"release:{rel.paths.root.name}"
    f.attrs["source"] = "release"
    f.attrs["sequence_json"] = json.dumps(meta)
    f.attrs["calibration_json"] = json.dumps(calib.to_release_json())
    f.attrs["k4a_json"] = json.dumps({t: calib[t].to_k4a_json() for t in CAMERA_TOKENS})
    f.attrs["markers_json"] = "null"
    f.attrs["marker_log_json"] = "null"
    f.attrs["timing_json"] = json.dumps(RigTiming().to_json())
    with ThreadPoolExecutor(max(1, cfg.workers)) as pool:
        for ci, token in enumerate(CAMERA_TOKENS):
            cam = calib[token]
            shards = rel.shards[token]
            frames = shards["color"].frames
            g = f.create_group(f"cameras/{token}")
            g.create_dataset("release_frame", data=frames)
            g.create_dataset("device_timestamp_us", data=(frames - 1) * period)
            items = list(rel.images(token, "color"))
            path = shards["color"].path

            def check_color(item, path=path, cam=cam):
                frame, data = item
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                if img is None:
                    raise ReleaseFormatError(f"{path}: column 'image', frame {frame}: not a decodable JPEG")
                if img.shape[:2] != (cam.color.height, cam.color.width):
                    raise ReleaseFormatError(f"{path}: column 'image', frame {frame}: {img.shape[1]}x{img.shape[0]}, "
                                             f"the calibration says {cam.color.width}x{cam.color.height}")
            list(pool.map(check_color, items))
            write_bytes_list(g, "color", [b for _, b in items])
            del items
            if "depth" in shards:
                dpath = shards["depth"].path

                def decode_depth(item, dpath=dpath, cam=cam):
                    frame, data = item
                    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
                    want = (cam.depth.height, cam.depth.width)
                    if img is None or img.dtype != np.uint16 or img.shape != want:
                        got = "undecodable" if img is None else f"{img.dtype} {img.shape}"
                        raise ReleaseFormatError(f"{dpath}: column 'depth', frame {frame}: expected a uint16 "
                                                 f"{want[1]}x{want[0]} PNG (mm), got {got}")
                    return img
                decoded = list(pool.map(decode_depth, rel.images(token, "depth")))
                depth = (np.stack(decoded) if decoded
                         else np.zeros((0, cam.depth.height, cam.depth.width), np.uint16))
                write_array(g, "depth", depth, chunk_frames=1, compression=cfg.compression)
            masks = [b""] * len(frames)
            if "mask" in shards:
                pos = {int(fr): i for i, fr in enumerate(frames)}
                for frame, data in rel.images(token, "mask"):
                    masks[pos[frame]] = data
            write_bytes_list(g, "mask", masks)
            gaps = np.flatnonzero(np.diff(frames) > 1)
            g.attrs["n_frames"] = len(frames)
            g.attrs["n_dropped"] = int(np.sum(np.diff(frames)[gaps] - 1)) if len(gaps) else 0
            g.attrs["dropped_before"] = (gaps + 1).astype(np.int64)
            g.attrs["color_size"] = [cam.color.height, cam.color.width]
            g.attrs["depth_size"] = [cam.depth.height, cam.depth.width]
            g.attrs["has_ir"] = False
            out.metrics[f"frames_{token}"] = len(frames)
            progress.advance("import cameras", ci + 1, len(CAMERA_TOKENS))


def read_imported_mask(ingest_h5, token: str, index: int) -> np.ndarray | None:
    """(H, W) bool hand mask of ingest frame `index` of an imported store (None where the release has none)."""
    data = np.asarray(ingest_h5[f"cameras/{token}/mask"][index], np.uint8).tobytes()
    if not data:
        return None
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) > 127


__all__ = ["INGEST_STAGE", "ImportConfig", "ImageIndex", "ReleaseSequence", "SHAPE_STAGE", "SYNC_STAGE",
           "TRACKING_STAGE", "import_release_sequence", "list_release_sequences", "open_release_sequence",
           "read_imported_mask"]
