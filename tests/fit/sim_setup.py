"""Stores for the fitting tests and benchmarks, built from a simulated session.

Until the real `sync` and `init` stages land, this writes stand-ins with the
layouts of docs/store-layout.md, published as ordinary stage files:

- `sync` from the simulator's ground-truth timeline (which file of each
  camera holds each trigger pulse; the pad frame nearest to it);
- `init` from the ground truth with realistic noise (`InitNoise`): SAM-style
  masks = the true hand masks (boxes from them, jittered), a HaMeR-style pose
  with per-sequence and per-frame orientation errors (~5-10 deg) and
  articulation noise in PCA space (fingertips 8-15 mm off), betas off the
  participant's, and the root joint triangulated with a few mm of error.

The fitting stages take the init `StageRef`, so the real init stage plugs in
unchanged.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from egopressure.hand import HandLayer
from egopressure.hand.pca import articulation_to_pca, pca_to_articulation
from egopressure.io.ingest import IngestConfig
from egopressure.io.raw import read_raw_session
from egopressure.io.store import SequenceStore, write_array
from egopressure.rig.camera import CAMERA_TOKENS, STATIC_TOKENS
from egopressure.rig.pad import apply_noise_floor, counts_to_kpa
from egopressure.stages.contract import StageDef, StageRef
from egopressure.stages.ingest import raw_ref, run_ingest
from egopressure.synth import load_groundtruth

SYNC_STANDIN = StageDef("sync", code="egopressure.synth.groundtruth", version="gt-standin-1")
INIT_STANDIN = StageDef("init", code="egopressure.synth.groundtruth", version="gt-standin-1")


@dataclass(frozen=True)
class InitNoise:
    """Noise of the init stand-in (per sequence bias + per frame)."""

    orient_bias_deg: float = 3.0
    orient_frame_deg: float = 6.0
    pca_bias: float = 0.05
    pca_frame: float = 0.06
    root_mm: float = 4.0
    betas_sigma: float = 0.6
    box_jitter_px: float = 3.0
    seed: int = 0


@dataclass
class SimSequence:
    """Stage references of one sequence of a simulated session."""

    name: str
    store: SequenceStore
    ingest: StageRef
    sync: StageRef
    init: StageRef
    gt_dir: Path
    is_calibration: bool


def _ref(store: SequenceStore, stage: str) -> StageRef:
    return StageRef.of(store, stage)


def _rotate(aa: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Compose axis-angle rotations: R(noise) @ R(aa), (N, 3)."""
    import cv2

    out = np.zeros_like(aa)
    for i in range(len(aa)):
        R = cv2.Rodrigues(noise[i].reshape(3, 1))[0] @ cv2.Rodrigues(aa[i].reshape(3, 1))[0]
        out[i] = cv2.Rodrigues(R)[0].ravel()
    return out


def _random_rot(rng, n, sigma_deg):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * np.deg2rad(rng.normal(0, sigma_deg, size=(n, 1)))


def write_gt_sync(store: SequenceStore, gt) -> StageRef:
    """The `sync` stand-in from the ground-truth timeline (all trigger pulses)."""
    from egopressure.io.ingest import IngestedSequence

    ing = _ref(store, "ingest")
    k = gt.timeline["trigger_index"]
    cf = np.full((len(k), len(CAMERA_TOKENS)), -1, np.int64)
    for c, tok in enumerate(CAMERA_TOKENS):
        cam = gt.cameras[tok]
        for i, kk in enumerate(k):
            r = cam.row_of_trigger(int(kk))
            if r is not None:
                cf[i, c] = r
    with IngestedSequence(Path(ing.path)) as s:
        force = s.force()
    pf = np.clip(gt.timeline["pad_frame"], 0, len(force) - 1)
    counts = apply_noise_floor(force[pf])

    def compute(out):
        out.h5["timeline/os_timestamp_us"] = gt.timeline["os_time_us"]
        out.h5["timeline/camera_frame"] = cf
        write_array(out.h5.require_group("pressure"), "force_counts", counts)
        write_array(out.h5["pressure"], "kpa", counts_to_kpa(counts))
        out.h5["pressure/pad_frame"] = pf
        out.summary["standin"] = "ground-truth timeline"

    return SYNC_STANDIN.run(store, {"ingest": ing}, None, compute).ref


def write_noisy_init(store: SequenceStore, gt, noise: InitNoise = InitNoise(), sync: StageRef | None = None) -> StageRef:
    """The `init` stand-in (layout: docs/store-layout.md `init`) from ground truth with `noise`."""
    from egopressure.hand.synthetic import synthetic_hand

    rng = np.random.default_rng([noise.seed, zlib.crc32(store.sequence.encode())])
    side = gt.attrs["hand_side"]
    model = synthetic_hand(side)
    layer = HandLayer(model)
    comps = np.asarray(model.hands_components)
    T = gt.n_frames
    V = len(STATIC_TOKENS)
    fp = gt.mano["full_pose"].astype(np.float64)
    betas_true = gt.mano["betas"].astype(np.float64)
    orient = _rotate(fp[:, :3], _random_rot(rng, 1, noise.orient_bias_deg).repeat(T, 0))
    orient = _rotate(orient, _random_rot(rng, T, noise.orient_frame_deg))
    pca = articulation_to_pca(fp[:, 3:], comps, 25)
    pca = pca + rng.normal(0, noise.pca_bias, (1, 25)) + rng.normal(0, noise.pca_frame, (T, 25))
    full = np.concatenate([orient, pca_to_articulation(pca, comps)], 1)
    betas = betas_true + rng.normal(0, noise.betas_sigma, (1, 10)) + rng.normal(0, 0.2, (T, 10))
    with torch.no_grad():
        t64 = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
        root_true = layer(t64(np.repeat(betas_true[None], T, 0)), full_pose=t64(fp), transl=t64(gt.mano["transl"])).joints[:, 0]
        root_init = layer(t64(betas), full_pose=t64(full)).joints[:, 0]
    root = root_true.numpy() + rng.normal(0, noise.root_mm / 1000.0, (T, 3))
    transl = root - root_init.numpy()
    masks = None
    boxes = np.full((T, V, 4), np.nan, np.float32)
    area = np.zeros((T, V), np.int64)
    for v, tok in enumerate(STATIC_TOKENS):
        cam = gt.cameras[tok]
        for t, kk in enumerate(gt.timeline["trigger_index"]):
            r = cam.row_of_trigger(int(kk))
            if r is None:
                continue
            m = cam.mask(r)
            if masks is None:
                masks = np.zeros((T, V) + m.shape, np.uint8)
            masks[t, v] = m
            area[t, v] = int(m.sum())
            if area[t, v]:
                ys, xs = np.nonzero(m)
                j = rng.normal(0, noise.box_jitter_px, 4)
                boxes[t, v] = [xs.min() - 4 + j[0], ys.min() - 4 + j[1], xs.max() + 5 + j[2], ys.max() + 5 + j[3]]
    used = area > 0
    flags = (used.sum(1) < 2).astype(np.uint8)
    upstream = {"ingest": _ref(store, "ingest")}
    if sync is not None:
        upstream["sync"] = sync

    def compute(out):
        f = out.h5
        f["boxes"] = boxes
        f.create_dataset("masks", data=masks, chunks=(1, 1) + masks.shape[2:], compression="gzip", compression_opts=1)
        f["mask_pixels"] = area
        f["mask_score"] = used.astype(np.float32)
        f["view_pose"] = np.repeat(full[:, None], V, 1).astype(np.float32)
        f["view_confidence"] = used.astype(np.float32)
        f["views_used"] = used
        f["root"] = root
        f["full_pose"] = full.astype(np.float32)
        f["pose_pca"] = pca.astype(np.float32)
        f["betas"] = betas.astype(np.float32)
        f["transl"] = transl
        f["flags"] = flags
        f.attrs["hand_side"] = side
        out.summary["standin"] = "noisy ground truth"

    return INIT_STANDIN.run(store, upstream, None, compute).ref


def prepare_session(session_dir: str | Path, store_root: str | Path, noise: InitNoise = InitNoise(),
                    sequences: list[str] | None = None) -> dict[str, SimSequence]:
    """Ingest every (or the named) sequence of a simulated session and write
    the sync and init stand-ins. Returns name -> SimSequence."""
    session = read_raw_session(session_dir)
    out = {}
    for name in sequences or list(session.sequences):
        store = SequenceStore(store_root, name, session.session_id)  # a workspace's slot: store/<session>/<name>/
        run_ingest(store, raw_ref(session, name), IngestConfig(workers=1), session=session)
        gt = load_groundtruth(session_dir, name)
        sync = write_gt_sync(store, gt)
        init = write_noisy_init(store, gt, noise, sync)
        out[name] = SimSequence(name, store, _ref(store, "ingest"), sync, init, Path(str(session_dir) + ".groundtruth"),
                                bool(gt.attrs["is_calibration"]))
    return out
