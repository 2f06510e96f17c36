"""Workspace status (egopressure.status): current / stale / missing per
(sequence, stage), against the config the workspace runs."""

from __future__ import annotations

import pytest

from egopressure.io.store import Workspace
from egopressure.status import save_run_config, workspace_config, workspace_config_path, workspace_status


def _states(rows):
    return {(r["sequence"], r["stage"]): r["state"] for r in rows}


@pytest.mark.slow
def test_a_stale_stage_makes_everything_downstream_stale(sim_session_dir, tmp_path_factory):
    from stage_chain import processed_tiny

    chain = processed_tiny(sim_session_dir, tmp_path_factory)
    ws = Workspace(chain.workspace)
    rows = workspace_status(ws, chain.config)
    assert rows and {r["state"] for r in rows} == {"current"}, rows
    changed = chain.config.model_copy(update={"init": chain.config.init.model_copy(update={"fit_iterations": 7})})
    states = _states(workspace_status(ws, changed))
    for (seq, stage), state in states.items():
        expect = "current" if stage in ("ingest", "sync", "tracking") else "stale"
        assert state == expect, (seq, stage, state)
    why = {(r["sequence"], r["stage"]): r["why"] for r in workspace_status(ws, changed)}
    gesture = next(s for s, st in states if st == "pose")
    assert why[(gesture, "init")] == "config changed"
    assert "init stale" in why[(gesture, "pose")] and "calibration stale" in why[(gesture, "pose")]


def test_the_workspace_config_is_its_services_else_its_last_runs(tmp_path):
    from egopressure.config import config_to_yaml, load_config

    ws = Workspace(tmp_path / "ws")
    assert workspace_config_path(ws) is None
    assert workspace_config(ws) == load_config()
    run = load_config(overrides=["pose.lr_pose=0.003"])
    path = save_run_config(ws, run, "s1-abc")
    assert path.parent.parent == ws.root / "runs" and workspace_config(ws) == run
    service = load_config(overrides=["pose.lr_pose=0.004"])
    (ws.root / "service-config.yaml").write_text(config_to_yaml(service))
    assert workspace_config_path(ws).name == "service-config.yaml" and workspace_config(ws) == service


def test_a_changed_raw_input_makes_ingest_stale(tiny_session, tmp_path):
    """(What follows a stale stage is stale too: the test above.)"""
    import cv2
    import numpy as np

    from egopressure.config import load_config
    from egopressure.io.raw import read_raw_session
    from egopressure.stages.ingest import raw_ref, run_ingest

    cfg = load_config()
    session = read_raw_session(tiny_session)
    seq = sorted(session.sequences)[0]
    ws = Workspace(tmp_path / "ws")
    store = ws.sequence(f"{session.session_id}/{seq}")
    run_ingest(store, raw_ref(session, seq), cfg.ingest, session)

    def states():
        return {r["stage"]: (r["state"], r["why"]) for r in workspace_status(ws, cfg) if r["stage"] == "ingest"}

    assert states() == {"ingest": ("current", "")}
    assert (ws.root / ".cache" / "raw-keys.json").is_file()  # the key is hashed once per change on disk
    ir = tiny_session / seq / "cam-3" / "ir" / "000002.png"
    img = cv2.imread(str(ir), cv2.IMREAD_UNCHANGED)
    before = ir.read_bytes()
    ir.touch()  # a newer mtime, the same bytes: the content key has not changed
    assert states() == {"ingest": ("current", "")}
    cv2.imwrite(str(ir), (img.astype(np.int32) + 1).clip(0, 65535).astype(np.uint16))
    assert ir.read_bytes() != before
    assert states() == {"ingest": ("stale", "raw input changed")}
