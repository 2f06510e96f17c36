"""Datasets of the pressure benchmarks over annotated stores (simulated, processed
or imported from the release).

A sample is one (sequence, timeline frame t, camera c) with an annotation, a
pad reading and a recorded frame of c. What a sample holds (`PressureDataset`,
S = `crop_size`):

- "image" (3, S, S) float32 RGB in [0, 1]; with `keypoints` != "none" a 4th
  channel, the 2.5D keypoint map (`keypoint_depth_map`: the 21 joints
  projected into the crop, value = camera-frame depth mm / depth_scale_mm);
- "pressure" (S, S) float32 kPa: the pad's pressure seen by the crop camera
  (pad homography, `egopressure.learn.crops`); the head-mounted camera uses
  its per-frame tracked pose;
- "valid" (S, S) bool: crop pixels inside the recorded image;
- "uv_pressure" (224, 224) float32 kPa: the annotation's UV pressure map
  (map x range[1] counts -> kPa) (`include_uv`);
- "vertices" (778, 3) float32 metres: the hand mesh V_hand in the crop
  camera's frame, from the annotation ("gt") or the pose predictions
  ("predicted", stage `pose_prediction`); "K" (3, 3) float32 the crop
  intrinsics (render with identity extrinsics);
- "keypoints_px" (21, 2), "keypoints_depth_mm" (21,): the joints of the
  keypoint source in the crop (NaN when "none");
- "index" (3,) int64: (sequence number in the dataset, t, camera index in
  CAMERA_TOKENS); "hand_left" bool; "contact" bool (any pressure > 0).

Crops: "hand" = a square of `crop_margin` x the hand's box around the
annotated mesh (the paper: "cropped with a margin around the hand"), "pad" =
around the projected sensing rectangle. Both are perspective-correct virtual
pinhole cameras (`crop_camera`).

Augmentation (training only, `AugmentConfig`): shift and rescale of the
window, rotation about the crop's optical axis, and background replacement:
chroma-key green pixels (the rig's green surround) outside the projected pad
(grown by `pad_margin_m`, so a green pad overlay is kept) are replaced by a
random smooth colour field. Random draws come from torch's global RNG, which
`egopressure.learn.train.fit` seeds per epoch and restores on resume.

Splits (`participant_split`): the paper's 15 train/validation and 6 test
participants of 21, proportionally on smaller sets (test = round(N x 6 / 21),
at least 1; validation = round(share x train/validation), at least 1 when
three or more remain). Camera selections (`CAMERA_SELECTIONS`): "ego" (d),
"exo" (2, 3, 4, 5: the views comparable to PressureVision's), "exo_novel"
(1, 6, 7), "static", "all".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import cv2
import h5py
import numpy as np
import torch
from pydantic import Field
from torch.utils.data import Dataset

from egopressure.configbase import ConfigBase, canonical_json, content_hash
from egopressure.io.frames import SequenceFrames
from egopressure.io.release_schema import ShapeAnnotation, read_shape_annotation
from egopressure.io.store import SequenceStore, Workspace
from egopressure.learn.crops import CropCamera, crop_camera, hand_window, pad_window
from egopressure.learn.models.keypoint_map import KeypointDepthMapConfig, keypoint_depth_map
from egopressure.rig.camera import CAMERA_TOKENS, EGO_TOKEN, STATIC_TOKENS
from egopressure.stages.contract import StageRef

CAMERA_SELECTIONS: dict[str, tuple[str, ...]] = {
    "ego": (EGO_TOKEN,),
    "exo": ("2", "3", "4", "5"),
    "exo_novel": ("1", "6", "7"),
    "static": STATIC_TOKENS,
    "all": CAMERA_TOKENS,
}
"""Named camera selections of the benchmarks (paper: train on 2, 3, 4, 5, test on 1, 6, 7)."""

PAPER_TEST_SHARE = 6 / 21
"""The paper's held-out share: 6 of 21 participants."""

POSE_PREDICTION_STAGE = "pose_prediction"


def resolve_cameras(cameras: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """A selection name ("ego", "exo", ...) or explicit tokens -> tokens."""
    if isinstance(cameras, str):
        if cameras in CAMERA_SELECTIONS:
            return CAMERA_SELECTIONS[cameras]
        cameras = tuple(c.strip() for c in cameras.split(",") if c.strip())
    out = tuple(str(c) for c in cameras)
    bad = [c for c in out if c not in CAMERA_TOKENS]
    if bad or not out:
        raise ValueError(f"cameras {cameras!r}: expected a selection {sorted(CAMERA_SELECTIONS)} or tokens of "
                         f"{CAMERA_TOKENS}")
    return out


class AugmentConfig(ConfigBase):
    """Training augmentation (paper: shift, rescale, rotate; plus background replacement)."""

    enabled: bool = True
    """Augment training samples (evaluation samples never are)."""
    shift: float = 0.1
    """Window centre shift, uniform in +-shift x window side."""
    scale: float = 1.2
    """Window side scaled by a log-uniform factor in [1/scale, scale]."""
    rotate_deg: float = 30.0
    """Rotation about the crop's optical axis, uniform in +-rotate_deg."""
    background: float = 0.5
    """Probability of replacing the green surround."""
    pad_margin_m: float = 0.015
    """The pad rectangle grown by this (metres) is never keyed."""


class DatasetConfig(ConfigBase):
    """How samples are cut from the annotated stores."""

    crop: Literal["hand", "pad"] = "hand"
    """Hand-centred or pad-centred crops."""
    crop_size: int = Field(256, ge=16)
    """Side S of the square network input, pixels."""
    crop_margin: float = 1.4
    """Window side / the longer side of the hand's (or pad's) box."""
    keypoints: Literal["none", "gt", "predicted"] = "none"
    """The 2.5D keypoint channel: none (RGB only), annotated joints, or predicted ones (stage `pose_prediction`)."""
    keypoint_map: KeypointDepthMapConfig = Field(default_factory=KeypointDepthMapConfig)
    """How the keypoint channel is drawn."""
    mesh: Literal["gt", "predicted"] = "gt"
    """V_hand (PressureFormer input, UV baking): the annotated mesh or the predicted one."""
    include_uv: bool = True
    """Add the UV pressure target."""
    min_visible: float = 0.5
    """A sample needs this share of the hand's vertices inside the recorded image."""
    frame_stride: int = Field(1, ge=1)
    """Use every n-th timeline frame."""
    augment: AugmentConfig = Field(default_factory=AugmentConfig)


class SplitConfig(ConfigBase):
    """Participant split and camera selections."""

    by: Literal["participant", "frames"] = "participant"
    """"participant": the paper's split; "frames": every sequence's frames in
    temporal blocks (train, then validation, then test; the same shares) - for
    data with a single participant (tests, smoke runs)."""

    test_participants: tuple[str, ...] | None = None
    """Explicit test participants; None: the last round(N x test_share) ids (at least 1)."""
    test_share: float = PAPER_TEST_SHARE
    """Held-out share of participants (paper: 6 of 21)."""
    val_share: float = 0.2
    """Validation share of the train/validation participants (15 -> 3)."""
    train_cameras: tuple[str, ...] = CAMERA_TOKENS
    """Cameras of the training and validation samples."""
    eval_cameras: tuple[str, ...] = CAMERA_TOKENS
    """Cameras of the test samples."""


@dataclass(frozen=True)
class ParticipantSplit:
    train: tuple[str, ...]
    val: tuple[str, ...]
    test: tuple[str, ...]


def participant_split(participants, cfg: SplitConfig | None = None) -> ParticipantSplit:
    """Split participant ids (see the module docstring). Deterministic: ids
    sorted, the test set taken from the end, validation from the end of the rest."""
    cfg = cfg or SplitConfig()
    ids = sorted(set(participants))
    if not ids:
        raise ValueError("participant_split: no participants")
    if cfg.test_participants is not None:
        unknown = sorted(set(cfg.test_participants) - set(ids))
        if unknown:
            raise ValueError(f"participant_split: test participants {unknown} are not in the data ({ids})")
        test = tuple(p for p in ids if p in cfg.test_participants)
    else:
        n_test = max(1, int(math.floor(len(ids) * cfg.test_share + 0.5)))
        if n_test >= len(ids):
            n_test = len(ids) - 1 if len(ids) > 1 else 1
        test = tuple(ids[-n_test:])
    rest = [p for p in ids if p not in test]
    n_val = int(math.floor(len(rest) * cfg.val_share + 0.5))
    if len(rest) >= 3:
        n_val = max(1, n_val)
    n_val = min(n_val, max(len(rest) - 1, 0))
    val = tuple(rest[len(rest) - n_val:]) if n_val else ()
    train = tuple(p for p in rest if p not in val)
    return ParticipantSplit(train, val, test)


# -- one annotated sequence ------------------------------------------------------------------------


@dataclass(frozen=True)
class AnnotatedSequence:
    """The stage references a dataset needs from one sequence's store."""

    ingest: StageRef
    sync: StageRef
    tracking: StageRef
    shape: StageRef
    pose_prediction: StageRef | None = None

    @property
    def name(self) -> str:
        return self.shape.sequence

    def key(self) -> str:
        refs = [self.ingest, self.sync, self.tracking, self.shape] + ([self.pose_prediction] if self.pose_prediction
                                                                      else [])
        return content_hash("|".join(f"{r.stage}:{r.key}" for r in refs))

    @staticmethod
    def from_store(store: SequenceStore, need_predictions: bool = False) -> "AnnotatedSequence":
        def ref(stage: str) -> StageRef:
            return StageRef.of(store, stage)

        pred = None
        if store.has(POSE_PREDICTION_STAGE):
            pred = ref(POSE_PREDICTION_STAGE)
        elif need_predictions:
            raise ValueError(f"sequence {store.id!r}: predicted poses need the {POSE_PREDICTION_STAGE!r} stage "
                             f"(egopressure.learn.pose_prediction.run_pose_prediction)")
        return AnnotatedSequence(ref("ingest"), ref("sync"), ref("tracking"), ref("shape"), pred)


def annotated_sequences(workspace: str | Workspace, sequences=None, need_predictions: bool = False
                        ) -> list[AnnotatedSequence]:
    """Every sequence of a workspace with a `shape` stage (or the named ones)."""
    ws = workspace if isinstance(workspace, Workspace) else Workspace(workspace)
    names = ws.sequences() if sequences is None else list(sequences)
    out = []
    for n in names:
        store = ws.sequence(n)
        if sequences is None and not store.has("shape"):
            continue
        out.append(AnnotatedSequence.from_store(store, need_predictions))
    return out


class _SequenceData:
    """Open files and the small arrays of one sequence (opened lazily per process)."""

    def __init__(self, seq: AnnotatedSequence):
        self.seq = seq
        self.frames = SequenceFrames(seq.ingest, seq.sync, seq.tracking)
        self.ann: ShapeAnnotation = read_shape_annotation(seq.shape.path)
        self._pred = h5py.File(seq.pose_prediction.path, "r") if seq.pose_prediction is not None else None
        if len(self.ann) != len(self.frames):
            raise ValueError(f"{seq.name}: shape has {len(self.ann)} frames, the timeline {len(self.frames)}")

    @cached_property
    def uv_kpa(self) -> np.ndarray:
        return self.ann.uv_pressure_kpa()

    @cached_property
    def pressure_kpa(self) -> np.ndarray:
        return self.frames.pressure_kpa()

    def predicted(self, t: int, token: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(joints (21, 3), vertices (778, 3)) in the rig camera's frame, or None."""
        if self._pred is None:
            return None
        c = CAMERA_TOKENS.index(token)
        j = self._pred["joints_cam"][t, c]
        if not np.isfinite(j).all():
            return None
        return j.astype(np.float64), self._pred["vertices_cam"][t, c].astype(np.float64)

    def close(self) -> None:
        self.frames.close()
        if self._pred is not None:
            self._pred.close()


# -- the dataset --------------------------------------------------------------------------------------


class PressureDataset(Dataset):
    """Samples of (sequence, frame, camera) (see the module docstring).

    Args:
        sequences: the annotated sequences.
        cameras: camera tokens (or a selection name) to draw samples from.
        cfg: how samples are cut.
        augment: apply `cfg.augment` (training).
        participants: keep only these participant ids (None: all).
        frame_block: keep the frames t with a <= t / T < b of every sequence (None: all).
    """

    def __init__(self, sequences: list[AnnotatedSequence], cameras, cfg: DatasetConfig | None = None,
                 augment: bool = False, participants=None, frame_block: tuple[float, float] | None = None):
        self.cfg = cfg or DatasetConfig()
        self.cameras = resolve_cameras(cameras)
        self.augment = bool(augment and self.cfg.augment.enabled)
        if self.cfg.keypoints == "predicted" or self.cfg.mesh == "predicted":
            missing = [s.name for s in sequences if s.pose_prediction is None]
            if missing:
                raise ValueError(f"PressureDataset: predicted poses requested but sequences {missing} have no "
                                 f"{POSE_PREDICTION_STAGE!r} stage")
        self.sequences = list(sequences)
        self._open: dict[int, _SequenceData] = {}
        self.meta: list[dict] = []
        self.samples: list[tuple[int, int, int]] = []
        keep = None if participants is None else set(participants)
        self.frame_block = frame_block
        for si, seq in enumerate(self.sequences):
            data = _SequenceData(seq)
            try:
                meta = data.frames.meta
                info = {"name": seq.name, "participant": meta.participant_id, "hand_side": meta.hand_side,
                        "gesture": meta.gesture}
                self.meta.append(info)
                if keep is not None and meta.participant_id not in keep:
                    continue
                self.samples += self._index(si, data)
            finally:
                data.close()

    def _index(self, si: int, data: _SequenceData) -> list[tuple[int, int, int]]:
        frames, ann = data.frames, data.ann
        valid_p = np.isfinite(data.pressure_kpa).all(axis=(1, 2))
        out = []
        n = len(frames)
        for t in range(0, n, self.cfg.frame_stride):
            if self.frame_block is not None and not (self.frame_block[0] <= t / n < self.frame_block[1]):
                continue
            if not (ann.has_annotation[t] and valid_p[t]):
                continue
            for token in self.cameras:
                if not frames.has(t, token):
                    continue
                R, T = frames.pose(t, token)
                if not (np.isfinite(R).all() and np.isfinite(T).all()):
                    continue
                if self._visible_share(ann.vertices[t], R, T, frames.calibration[token].color) < self.cfg.min_visible:
                    continue
                if (self.cfg.keypoints == "predicted" or self.cfg.mesh == "predicted") \
                        and data.predicted(t, token) is None:
                    continue
                out.append((si, t, CAMERA_TOKENS.index(token)))
        return out

    @staticmethod
    def _visible_share(vertices: np.ndarray, R, T, intr) -> float:
        from egopressure.learn.crops import undistorted_projection

        uv, z = undistorted_projection(np.asarray(vertices, np.float64), R, T, intr)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= intr.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= intr.height - 1)
        return float(inside.mean())

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def participants(self) -> list[str]:
        return sorted({self.meta[si]["participant"] for si, _, _ in self.samples})

    def data(self, si: int) -> _SequenceData:
        if si not in self._open:
            self._open[si] = _SequenceData(self.sequences[si])
        return self._open[si]

    def close(self) -> None:
        for d in self._open.values():
            d.close()
        self._open.clear()

    def __getstate__(self):  # DataLoader workers reopen the files
        state = dict(self.__dict__)
        state["_open"] = {}
        return state

    def crop_of(self, index: int, rng: np.random.Generator | None = None) -> CropCamera:
        """The crop camera of sample `index` (augmented when `rng` is given)."""
        si, t, ci = self.samples[index]
        d = self.data(si)
        token = CAMERA_TOKENS[ci]
        R, T = d.frames.pose(t, token)
        intr = d.frames.calibration[token].color
        cfg = self.cfg
        if cfg.crop == "hand":
            center, side = hand_window(d.ann.vertices[t].astype(np.float64), R, T, intr, cfg.crop_margin)
        else:
            center, side = pad_window(R, T, intr, cfg.crop_margin)
        rot = 0.0
        if rng is not None:
            a = cfg.augment
            center = center + rng.uniform(-a.shift, a.shift, 2) * side
            side = side * float(np.exp(rng.uniform(-np.log(a.scale), np.log(a.scale))))
            rot = float(np.deg2rad(rng.uniform(-a.rotate_deg, a.rotate_deg)))
        return crop_camera(intr, R, T, center, side, cfg.crop_size, rot)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        si, t, ci = self.samples[index]
        d = self.data(si)
        token = CAMERA_TOKENS[ci]
        cfg = self.cfg
        rng = np.random.default_rng(int(torch.randint(0, 2**62, ()).item())) if self.augment else None
        cam = self.crop_of(index, rng)
        maps = cam.remap_tables()
        bgr = d.frames.color(t, token)
        crop = cam.crop_image(bgr, maps)
        valid = cam.valid_mask(maps)
        if rng is not None and rng.random() < cfg.augment.background:
            crop = replace_green_background(crop, cam, rng, cfg.augment.pad_margin_m)
        rgb = np.ascontiguousarray(crop[..., ::-1], dtype=np.float32) / 255.0
        image = torch.from_numpy(rgb.transpose(2, 0, 1).copy())
        pressure = np.where(valid, cam.pressure(d.pressure_kpa[t]), 0.0).astype(np.float32)
        # keypoints and mesh in the crop camera frame
        joints_gt = cam.world_to_camera(d.ann.joint_position[t].astype(np.float64))
        verts_gt = cam.world_to_camera(d.ann.vertices[t].astype(np.float64))
        pred = d.predicted(t, token) if (cfg.keypoints == "predicted" or cfg.mesh == "predicted") else None
        if pred is not None:
            joints_pred = pred[0] @ cam.R_v.T
            verts_pred = pred[1] @ cam.R_v.T
        joints = {"gt": joints_gt, "predicted": joints_pred if pred is not None else None}.get(cfg.keypoints)
        verts = verts_gt if cfg.mesh == "gt" else verts_pred
        kp_px = np.full((21, 2), np.nan, np.float32)
        kp_mm = np.full(21, np.nan, np.float32)
        if joints is not None:
            uv, z = cam.project_camera(joints)
            kp_px, kp_mm = uv.astype(np.float32), (z * 1000.0).astype(np.float32)
            kmap = keypoint_channel(kp_px, kp_mm, (cfg.crop_size, cfg.crop_size), cfg.keypoint_map)
            image = torch.cat([image, torch.from_numpy(kmap)[None]], 0)
        out = {
            "image": image,
            "pressure": torch.from_numpy(pressure),
            "valid": torch.from_numpy(valid),
            "vertices": torch.from_numpy(verts.astype(np.float32)),
            "K": torch.from_numpy(cam.K.astype(np.float32)),
            "keypoints_px": torch.from_numpy(kp_px),
            "keypoints_depth_mm": torch.from_numpy(kp_mm),
            "index": torch.tensor([si, t, ci], dtype=torch.int64),
            "hand_left": torch.tensor(d.ann.hand_side == "left"),
            "contact": torch.tensor(bool((d.pressure_kpa[t] > 0).any())),
        }
        if cfg.include_uv:
            out["uv_pressure"] = torch.from_numpy(np.ascontiguousarray(d.uv_kpa[t], np.float32))
        return out


def keypoint_channel(keypoints_px: np.ndarray, depth_mm: np.ndarray, image_size: tuple[int, int],
                     cfg: KeypointDepthMapConfig) -> np.ndarray:
    """The 2.5D keypoint channel (H, W) float32, identical to
    `keypoint_depth_map` (disc mode drawn per joint in its bounding box, which
    is what makes it cheap enough per sample; skeleton mode delegates)."""
    if cfg.mode != "disc":
        return keypoint_depth_map(keypoints_px, depth_mm, image_size, cfg)
    h, w = int(image_size[0]), int(image_size[1])
    kp = np.asarray(keypoints_px, np.float32)
    dep = np.asarray(depth_mm, np.float32)
    nearest = np.full((h, w), np.inf, np.float32)
    r = np.float32(cfg.radius_px)
    r2 = r * r
    for (x, y), z in zip(kp, dep):
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z) and z > 0):
            continue
        x0, x1 = max(int(np.floor(x - r)), 0), min(int(np.ceil(x + r)), w - 1)
        y0, y1 = max(int(np.floor(y - r)), 0), min(int(np.ceil(y + r)), h - 1)
        if x1 < x0 or y1 < y0:
            continue
        ys = np.arange(y0, y1 + 1, dtype=np.float32)[:, None]
        xs = np.arange(x0, x1 + 1, dtype=np.float32)[None, :]
        inside = (xs - x) ** 2 + (ys - y) ** 2 <= r2
        patch = nearest[y0:y1 + 1, x0:x1 + 1]
        np.minimum(patch, np.where(inside, z, np.inf), out=patch)
    return np.where(np.isfinite(nearest), nearest / np.float32(cfg.depth_scale_mm), 0).astype(np.float32)


def replace_green_background(bgr: np.ndarray, cam: CropCamera, rng: np.random.Generator,
                             pad_margin_m: float = 0.015) -> np.ndarray:
    """Replace chroma-key green pixels outside the projected pad (grown by
    `pad_margin_m`) by a random smooth colour field; (S, S, 3) uint8 BGR in and out."""
    key = green_key(bgr)
    poly = cam.pad_polygon(pad_margin_m)
    pad = np.zeros(key.shape, np.uint8)
    if np.isfinite(poly).all():
        cv2.fillConvexPoly(pad, np.round(poly * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    key &= pad == 0
    if not key.any():
        return bgr
    s = bgr.shape[0]
    n = int(rng.integers(2, 6))
    field = rng.uniform(0, 255, (n, n, 3)).astype(np.float32)
    field = cv2.resize(field, (bgr.shape[1], s), interpolation=cv2.INTER_CUBIC)
    field += rng.normal(0, rng.uniform(2, 12), field.shape).astype(np.float32)
    field = np.clip(field, 0, 255).astype(np.uint8)
    # soften the key's edge by one pixel so no green fringe stays
    soft = cv2.GaussianBlur(key.astype(np.float32), (3, 3), 0)[..., None]
    out = bgr.astype(np.float32) * (1 - soft) + field.astype(np.float32) * soft
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def green_key(bgr: np.ndarray, dominance: float = 1.25, min_green: int = 40) -> np.ndarray:
    """(H, W) bool chroma key: green exceeds red and blue by `dominance` x."""
    b, g, r = (bgr[..., i].astype(np.int32) for i in range(3))
    return (g * 100 > r * int(dominance * 100)) & (g * 100 > b * int(dominance * 100)) & (g >= min_green)


# -- building the benchmark splits ---------------------------------------------------------------------


def dataset_key(sequences: list[AnnotatedSequence], cfg: DatasetConfig, split: SplitConfig) -> str:
    """Content key of a dataset: its sequences' stage keys and both configs."""
    payload = {"sequences": sorted((s.name, s.key()) for s in sequences), "data": cfg.model_dump(mode="json"),
               "split": split.model_dump(mode="json")}
    return content_hash(canonical_json(payload))


@dataclass
class BenchmarkData:
    """The three splits of a benchmark."""

    train: PressureDataset
    val: PressureDataset | None
    test: PressureDataset
    split: ParticipantSplit
    key: str
    annotation_sources: dict[str, str]


def build_datasets(sequences: list[AnnotatedSequence], cfg: DatasetConfig | None = None,
                   split_cfg: SplitConfig | None = None) -> BenchmarkData:
    """Train / validation / test datasets over the participant split, with
    the split's camera selections (training and validation: train_cameras)."""
    cfg = cfg or DatasetConfig()
    split_cfg = split_cfg or SplitConfig()
    if not sequences:
        raise ValueError("build_datasets: no annotated sequences")
    participants = set()
    sources = {}
    for s in sequences:
        with h5py.File(s.shape.path, "r") as f:
            src = f.attrs.get("annotation_source", "pipeline")
            sources[s.name] = src.decode() if isinstance(src, bytes) else str(src)
        with h5py.File(s.ingest.path, "r") as f:
            import json

            participants.add(str(json.loads(f.attrs["sequence_json"])["participant"]["id"]))
    if split_cfg.by == "frames":
        ids = tuple(sorted(participants))
        split = ParticipantSplit(ids, ids, ids)
        a = 1.0 - split_cfg.test_share
        v = a - split_cfg.val_share * a
        train = PressureDataset(sequences, split_cfg.train_cameras, cfg, augment=True, frame_block=(0.0, v))
        val = PressureDataset(sequences, split_cfg.train_cameras, cfg, frame_block=(v, a)) if v < a else None
        test = PressureDataset(sequences, split_cfg.eval_cameras, cfg, frame_block=(a, 1.0 + 1e-9))
        return BenchmarkData(train, val, test, split, dataset_key(sequences, cfg, split_cfg), sources)
    split = participant_split(participants, split_cfg)
    train = PressureDataset(sequences, split_cfg.train_cameras, cfg, augment=True, participants=split.train)
    val = PressureDataset(sequences, split_cfg.train_cameras, cfg, participants=split.val) if split.val else None
    test = PressureDataset(sequences, split_cfg.eval_cameras, cfg, participants=split.test)
    return BenchmarkData(train, val, test, split, dataset_key(sequences, cfg, split_cfg), sources)


def collate(batch: list[dict]) -> dict[str, torch.Tensor]:
    """Stack samples (the default collate of dicts of tensors)."""
    return {k: torch.stack([b[k] for b in batch]) for k in batch[0]}


__all__ = ["AnnotatedSequence", "AugmentConfig", "BenchmarkData", "CAMERA_SELECTIONS", "DatasetConfig",
           "PAPER_TEST_SHARE", "POSE_PREDICTION_STAGE", "ParticipantSplit", "PressureDataset", "SplitConfig",
           "annotated_sequences", "build_datasets", "collate", "dataset_key", "green_key", "keypoint_channel", "participant_split",
           "replace_green_background", "resolve_cameras"]
