"""What `process_session` publishes of the QA stage, besides the stage files:

- the static QA report of the session's annotated sequences
  (`egopressure.qa.report`, in `<workspace>/reports/<session>-qa/`), logged
  as the flow's MLflow run's `qa_report` artifacts;
- per sequence whose QA ran in this flow run, into its nested MLflow run:
  the Losses-by-Stages table (`qa/table.json`, and its cells as metrics
  `qa/<loss>/<rows>/<stage>`), the report's images of the sequence, and the
  annotated mesh of its peak-pressure frame as PLY (`meshes/`, via trimesh).
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Mapping
from pathlib import Path

import h5py
import numpy as np

from egopressure.io.store import Workspace, sequence_id
from tasks.mlflow_records import MlflowProgress, MlflowTarget


def table_metrics(table: Mapping) -> dict[str, float]:
    """The Losses-by-Stages cells as flat metric names (`qa/L_M/overall/shape`)."""
    out = {}
    for loss in ("L_M", "L_D"):
        for rows, by_stage in table.get(loss, {}).items():
            for stage, v in by_stage.items():
                if v is not None and not math.isnan(v):
                    out[f"qa/{loss}/{rows}/{stage}"] = float(v)
    for k, v in (table.get("groundtruth") or {}).items():
        if isinstance(v, (int, float)) and not math.isnan(v):
            out[f"qa/groundtruth/{k}"] = float(v)
    return out


def peak_frame_mesh(ws: Workspace, sequence: str, out_dir: Path) -> Path | None:
    """The shape stage's mesh at the annotated frame with the most measured
    pressure, as `<session>--<sequence>_t<frame>.ply` in `out_dir` (`sequence`:
    its id or a unique bare name); None if nothing is annotated."""
    import trimesh

    from egopressure.hand.loader import load_hand_model

    store = ws.sequence(sequence)
    with h5py.File(store.stage_path("shape"), "r") as f:
        ann = f["has_annotation"][()].astype(bool)
        if not ann.any():
            return None
        rng = f["pressure_map_range"][()]
        t = int(np.flatnonzero(ann)[np.argmax(np.nan_to_num(rng[ann, 1]))])
        verts = f["vertices"][t]
        model = load_hand_model(str(f.attrs.get("hand_model", "synthetic")), str(f.attrs.get("hand_side", "right")))
    path = out_dir / f"{store.file_stem}_t{t:05d}.ply"
    trimesh.Trimesh(verts, np.asarray(model.faces), process=False).export(path)
    return path


def publish_qa(workspace: str | Path, session_id: str, sequences: list[str], qa_computed: list[str],
               parent: MlflowTarget | None, seq_runs: Mapping[str, MlflowTarget]) -> Path | None:
    """Write the session's QA report and log it (see module docstring).
    `sequences`: the session's sequences with a QA stage; `qa_computed`: those
    whose QA ran in this flow run (bare names of the session). Returns the
    report page, None if no sequence has QA."""
    from egopressure.qa.report import write_report

    ws = Workspace(workspace)
    if not sequences:
        return None
    out = ws.reports_dir / f"{session_id}-qa"
    page = write_report(ws, out, [sequence_id(session_id, s) for s in sequences])
    if parent is not None:
        MlflowProgress(parent).artifact(str(out), "qa_report")
    for seq in qa_computed:
        target = seq_runs.get(seq)
        if target is None:
            continue
        progress = MlflowProgress(target)
        store = ws.sequence(sequence_id(session_id, seq))
        with h5py.File(store.stage_path("qa"), "r") as f:
            table = json.loads(f.attrs["table_json"])
        for k, v in table_metrics(table).items():
            progress.metric(k, v)
        progress.flush()
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "table.json"
            p.write_text(json.dumps(table, indent=1, sort_keys=True))
            progress.artifact(str(p), "qa")
            mesh = peak_frame_mesh(ws, store.id, Path(d))
            if mesh is not None:
                progress.artifact(str(mesh), "meshes")
        for img in sorted(out.glob(f"{store.file_stem}_*.png")):
            progress.artifact(str(img), "qa")
    return page


__all__ = ["peak_frame_mesh", "publish_qa", "table_metrics"]
