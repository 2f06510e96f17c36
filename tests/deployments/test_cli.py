"""The library commands of the CLI (report, evaluate-clicks): what they do on
a workspace that lacks what they need."""

from typer.testing import CliRunner

from deployments.cli import app


def _text(result) -> str:
    """The command's output with rich's line wrapping undone."""
    return " ".join(result.output.split())


def test_report_without_a_store_says_so(tmp_path):
    r = CliRunner().invoke(app, ["report", str(tmp_path / "nothing-here")])
    assert r.exit_code == 1 and "no store at" in r.output


def test_report_of_a_store_without_qa_writes_an_empty_report(tmp_path):
    (tmp_path / "ws" / "store").mkdir(parents=True)
    r = CliRunner().invoke(app, ["report", str(tmp_path / "ws")])
    assert r.exit_code == 0, r.output
    assert "0 sequence(s) with a QA stage" in (tmp_path / "ws" / "reports" / "report.md").read_text()


def test_evaluate_clicks_names_a_sequence_the_workspace_lacks(tmp_path):
    clicks = tmp_path / "clicks.csv"
    clicks.write_text("sequence,frame,camera,finger,u,v\np_009_index_press_high_right,3,2,index,100.5,80.25\n")
    (tmp_path / "ws" / "store").mkdir(parents=True)
    r = CliRunner().invoke(app, ["evaluate-clicks", str(clicks), "-w", str(tmp_path / "ws")])
    assert r.exit_code == 1 and "no sequence 'p_009_index_press_high_right'" in _text(r)


def test_evaluate_clicks_reports_a_bad_field_with_file_and_line(tmp_path):
    clicks = tmp_path / "clicks.csv"
    clicks.write_text("sequence,frame,camera,finger,u,v\ns,3,2,index,100.5,80.25\ns,4,2,elbow,1,2\n")
    r = CliRunner().invoke(app, ["evaluate-clicks", str(clicks), "-w", str(tmp_path)])
    assert r.exit_code != 0
    assert f"{clicks}:3" in str(r.exception) and "finger" in str(r.exception)


def _flat_store(ws, session_dir):
    """A store of the pre-session layout: store/<sequence>/, ingested by the real stage."""
    from egopressure.io.ingest import IngestConfig
    from egopressure.io.raw import read_raw_session
    from egopressure.io.store import SequenceStore
    from egopressure.stages.ingest import raw_ref, run_ingest

    s = read_raw_session(session_dir)
    seq = sorted(s.sequences)[0]
    run_ingest(SequenceStore(ws / "store", seq), raw_ref(s, seq), IngestConfig(), s)
    return s.session_id, seq


def test_status_of_a_flat_store_says_how_to_migrate_and_migrate_does(tiny_session, tmp_path):
    ws = tmp_path / "ws"
    session, seq = _flat_store(ws, tiny_session)
    r = CliRunner().invoke(app, ["status", str(ws)])
    assert r.exit_code == 2 and "egopressure migrate" in _text(r) and "flat layout" in _text(r)
    r = CliRunner().invoke(app, ["migrate", str(ws)])
    assert r.exit_code == 0, r.output
    assert f"store/{seq} -> store/{session}/{seq}" in _text(r)
    assert (ws / "store" / session / seq / "ingest.h5").is_file()
    r = CliRunner().invoke(app, ["status", str(ws), "--session", session])
    assert r.exit_code == 0 and "flat layout" not in _text(r)
    from egopressure.config import load_config
    from egopressure.io.store import Workspace
    from egopressure.status import workspace_status

    rows = workspace_status(Workspace(ws), load_config(), [session])
    assert {(r["sequence"], r["state"]) for r in rows if r["stage"] == "ingest"} == {(f"{session}/{seq}", "current")}
    assert _text(CliRunner().invoke(app, ["migrate", str(ws)])).endswith("nothing to migrate")
