"""The export stage: one annotated sequence -> the public release layout, under
its session's release root (`release_root_for`); the writer and the layout:
`egopressure.io.release`. The stage file records the manifest of every file
written; a re-run whose stage key matches but whose files are gone or changed
exports again."""

from __future__ import annotations

import json
from pathlib import Path

import h5py

from egopressure.assets import hand_model_files
from egopressure.io.frames import SequenceFrames
from egopressure.io.release import ExportConfig, export_sequence
from egopressure.io.release_schema import read_shape_annotation
from egopressure.io.store import SequenceStore, StageWriter
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.stages.contract import StageDef, StageRef, StageResult

STAGE = StageDef("export", code=__name__, version="1", files=hand_model_files)


def release_root_for(store: SequenceStore, cfg: ExportConfig) -> Path:
    """The release root of the store's session: `<release_dir>/<session>/`,
    `cfg.release_dir` resolved against the workspace (the store root's
    parent). A release root per session, because two sessions may hold
    sequences of the same release name `<participant>_<gesture>_<hand>` (a
    gesture recorded again): each root is a complete release layout, and
    `import-release` of it gets the session back by the root's name."""
    p = Path(cfg.release_dir)
    base = p if p.is_absolute() else store.root.parent / p
    return base / store.session if store.session else base


def run_export(store: SequenceStore, ingest: StageRef, sync: StageRef, tracking: StageRef, init: StageRef | None,
               shape: StageRef, cfg: ExportConfig, progress: Progress = NULL_PROGRESS) -> StageResult:
    """Export the sequence to the release layout (see the module docstring).

    Returns the stage result; `summary` holds the release root, the sequence's
    three paths and the totals; the full manifest is in the stage file."""
    upstream = {"ingest": ingest, "sync": sync, "tracking": tracking, "shape": shape}
    if init is not None:
        upstream["init"] = init
    key = STAGE.key(list(upstream.values()), cfg)
    if store.has(STAGE.name, key) and not _manifest_intact(store):
        progress.message(f"export {store.id}: release files changed or missing; exporting again")
        store.delete(STAGE.name)
    root = release_root_for(store, cfg)

    def compute(out: StageWriter) -> None:
        with SequenceFrames(ingest, sync, tracking) as frames:
            ann = read_shape_annotation(shape.path)
            init_masks = None
            if init is not None and cfg.mask_source == "init":
                init_masks = h5py.File(init.path, "r")
            try:
                manifest = export_sequence(frames, ann, root, cfg, init_masks, progress)
            finally:
                if init_masks is not None:
                    init_masks.close()
        out.h5.attrs["manifest_json"] = json.dumps(manifest, sort_keys=True)
        out.metrics["files"] = len(manifest["files"])
        out.metrics["bytes"] = sum(f["bytes"] for f in manifest["files"].values())
        out.metrics["frames"] = manifest["frames"]
        out.metrics["annotated_frames"] = manifest["annotated_frames"]
        out.summary.update({k: manifest[k] for k in ("release_root", "participant", "sequence", "frames")})

    return STAGE.run(store, upstream, cfg, compute)


def read_export_manifest(store: SequenceStore) -> dict:
    """The manifest recorded by the export stage of `store`."""
    with store.open(STAGE.name) as f:
        return json.loads(f.attrs["manifest_json"])


def _manifest_intact(store: SequenceStore) -> bool:
    try:
        m = read_export_manifest(store)
    except Exception:
        return False
    root = Path(m["release_root"])
    for rel, info in m["files"].items():
        p = root / rel
        if not p.is_file() or p.stat().st_size != info["bytes"]:
            return False
    return True


__all__ = ["STAGE", "read_export_manifest", "release_root_for", "run_export"]
