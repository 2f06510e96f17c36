"""Sessions are namespaced in the store: a participant who records the same
gestures in a later session gets the same sequence names, and both sessions
keep their annotations, in status, in the QA reports and in the release."""

from __future__ import annotations

import json

import pytest

from egopressure.config import load_config
from egopressure.io.store import Workspace
from egopressure.stages.registry import stages_for
from egopressure.status import workspace_status
from flows.export import export_release
from flows.process_session import run_process_session

pytestmark = [pytest.mark.services, pytest.mark.slow]

PARTICIPANT = 303
SESSIONS = ("synthetic-session", "lab-2026-02-01")


def test_two_sessions_with_the_same_sequence_names_keep_both(lab, tmp_path):
    names = lab.sequences(PARTICIPANT)
    sessions = {sid: lab.session(sid, PARTICIPANT, into=tmp_path, session_id=sid) for sid in SESSIONS}
    ws_dir = tmp_path / "ws"
    cfg = load_config(preset="quick", overrides=[
        f"runtime.mlflow_tracking_uri={lab.env['MLFLOW_TRACKING_URI']}", f"runtime.mlflow_experiment=sessions-{tmp_path.name}",
        "runtime.torch_threads=1", f"runtime.dask_address={lab.scheduler.url}"])
    rows = {sid: run_process_session(path, ws_dir, cfg) for sid, path in sessions.items()}
    for sid in SESSIONS:  # the second session's stages ran in its own slot: no cache hit on the first's
        assert {r["status"] for r in rows[sid]} == {"ran"}, (sid, rows[sid])

    ws = Workspace(ws_dir)
    assert ws.sessions() == sorted(SESSIONS)
    assert ws.sequences() == sorted(f"{sid}/{n}" for sid in SESSIONS for n in names)
    gesture = next(n for n in names if "calibration" not in n)
    shapes = [ws.sequence(f"{sid}/{gesture}").info("shape") for sid in SESSIONS]
    assert shapes[0].write_id != shapes[1].write_id  # two outputs, neither replaced the other
    with pytest.raises(Exception, match="several sessions"):
        ws.sequence(gesture)  # a bare name is ambiguous now

    status = workspace_status(ws, cfg)
    assert {r["session"] for r in status} == set(SESSIONS)
    assert {r["state"] for r in status} == {"current"}
    for sid in SESSIONS:
        per_seq = {(r["sequence"], r["stage"]) for r in status if r["session"] == sid}
        assert per_seq == {(f"{sid}/{n}", st) for n in names for st in stages_for("calibration" in n)}
        report = (ws.reports_dir / f"{sid}-qa" / "report.md").read_text()
        assert f"{sid}/{gesture}" in report

    exported = export_release(str(ws_dir))
    roots = {r["sequence"]: r["summary"]["release_root"] for r in exported}
    assert roots == {f"{sid}/{gesture}": str(ws_dir / "release" / sid) for sid in SESSIONS}
    for sid in SESSIONS:  # each session is a complete release root under the release's own names
        config = ws_dir / "release" / sid / "configs" / f"p_{PARTICIPANT:03d}" / f"{gesture}.json"
        assert json.loads(config.read_text())["participant"]["sequence_name"] == gesture
