"""A simulated sequence in a store (ingest + a sync stand-in from the ground
truth), for the init stage's tests and benchmark."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from egopressure.io.ingest import IngestConfig
from egopressure.io.raw import read_raw_session
from egopressure.io.store import SequenceStore
from egopressure.rig.camera import CAMERA_TOKENS
from egopressure.stages.contract import StageRef
from egopressure.stages.ingest import raw_ref, run_ingest


def blank_camera(session_dir: Path, sequence: str, token: str) -> None:
    """Make camera `token` never see the hand: every colour frame becomes
    uniform surround green and every depth frame has no measurement."""
    cam = Path(session_dir) / sequence / f"cam-{token}"
    for p in sorted((cam / "color").glob("*.jpg")):
        img = cv2.imread(str(p))
        img[:] = (40, 150, 40)
        cv2.imwrite(str(p), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    for p in sorted((cam / "depth").glob("*.png")):
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(p), np.zeros_like(d))


def sync_from_groundtruth(store: SequenceStore, session_dir: Path, sequence: str) -> StageRef:
    """A `sync` stage file built from the simulator's ground truth timeline
    (stands in for the sync stage, which is wired separately)."""
    from egopressure.configbase import content_hash
    from egopressure.synth.groundtruth import load_groundtruth

    gt = load_groundtruth(session_dir, sequence)
    K = gt.n_frames
    cf = np.full((K, len(CAMERA_TOKENS)), -1, np.int64)
    for c, tok in enumerate(CAMERA_TOKENS):
        for r, k in enumerate(gt.cameras[tok].trigger_index):
            cf[int(k), c] = r
    key = content_hash(f"gt-sync:{session_dir}:{sequence}")
    with store.publish("sync", key, {"from": "groundtruth"}) as out:
        out.h5.create_dataset("timeline/os_timestamp_us", data=gt.timeline["os_time_us"])
        out.h5.create_dataset("timeline/camera_frame", data=cf)
        out.h5.create_dataset("pressure/kpa", data=gt.pressure["grid_kpa"])
        out.h5.create_dataset("pressure/force_counts", data=gt.pressure["grid_kpa"])
    return StageRef(sequence, "sync", key, str(store.stage_path("sync")))


def ingest_and_sync(session_dir: Path, sequence: str, store_root: Path) -> tuple[SequenceStore, StageRef, StageRef]:
    session = read_raw_session(session_dir)
    store = SequenceStore(store_root, sequence)
    ing = run_ingest(store, raw_ref(session, sequence), IngestConfig(workers=1), session)
    return store, ing.ref, sync_from_groundtruth(store, session_dir, sequence)


def gt_masks(gt, token: str, n_frames: int) -> list[np.ndarray | None]:
    """Ground-truth hand mask of camera `token` per timeline frame (None where dropped)."""
    cam = gt.cameras[token]
    out = []
    for k in range(n_frames):
        r = cam.row_of_trigger(k)
        out.append(None if r is None else cam.mask(r))
    return out
