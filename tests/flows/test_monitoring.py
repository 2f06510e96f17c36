"""What a run shows in the dashboards (flows/monitoring.py): tags, the quality
table, the HTML report; plain functions, no server."""

import json

from egopressure.stages.registry import STAGES
from flows.monitoring import (QUALITY_STAGE, artifact_key, html_files_named_in, html_report, links_markdown,
                              quality_markdown, quality_rows, quality_table, session_id_of, session_tags, stage_rows,
                              table_stage)
from tiny_session import write_tiny_session


def _rows(stages, seqs=("s1", "s2"), failed=()):
    rows = []
    for seq in seqs:
        for i, st in enumerate(stages):
            bad = (seq, st) in failed
            rows.append({"sequence": seq, "stage": st, "state": "Failed" if bad else "Completed",
                         "status": "failed" if bad else "ran", "key": f"{seq}{st}".ljust(32, "0"),
                         "metrics": {} if bad else {f"m{i}": 1.0 + i, "share": 0.5}, "error": "boom" if bad else "",
                         "summary": {}})
    return rows


def test_session_tags_name_session_participants_and_sequences(tmp_path):
    s = write_tiny_session(tmp_path / "s", sequences=("p_007_calibration_routine_right", "p_008_press_palm_low_left"))
    assert session_tags(s) == ["participant:p_007", "participant:p_008", "sequence:p_007_calibration_routine_right",
                               "sequence:p_008_press_palm_low_left", "session:tiny-0"]
    assert session_id_of(s) == "tiny-0"


def test_session_tags_survive_broken_metadata(tmp_path):
    s = write_tiny_session(tmp_path / "folder")
    (s / "p_001_press_palm_low_right" / "sequence.json").write_text("{broken")
    tags = session_tags(s)
    assert "sequence:p_001_press_palm_low_right" in tags and "participant:p_001" in tags  # from the other one
    (s / "session.json").write_text("nope")
    assert session_tags(s) == ["session:folder"]  # the folder name, and no crash


def test_quality_table_uses_the_qa_stage_else_the_last_stage():
    assert table_stage(_rows(list(STAGES))) == QUALITY_STAGE
    stages = list(STAGES)[:list(STAGES).index(QUALITY_STAGE)]  # a run that has not got to QA
    assert table_stage(_rows(stages)) == stages[-1]
    stage, names, per_seq = quality_table(_rows(stages))
    last = len(stages) - 1
    assert stage == stages[-1] and names == [f"m{last}", "share"]
    assert per_seq == {"s1": {f"m{last}": 1.0 + last, "share": 0.5}, "s2": {f"m{last}": 1.0 + last, "share": 0.5}}


def test_quality_markdown_lists_every_sequence_with_its_status():
    stages = list(STAGES)
    md = quality_markdown("sess-1", _rows(stages, failed={("s2", QUALITY_STAGE)}))
    lines = md.splitlines()
    assert lines[0] == "# Quality: session sess-1"
    assert f"`{QUALITY_STAGE}`" in md
    row1 = next(ln for ln in lines if ln.startswith("| s1 |"))
    row2 = next(ln for ln in lines if ln.startswith("| s2 |"))
    assert "| ran |" in row1 and "0.5" in row1
    assert "| failed |" in row2 and "0.5" not in row2
    assert quality_markdown("x", []) .endswith("No stage ran.\n")


def test_html_report_is_self_contained_and_escaped():
    rows = _rows(list(STAGES))
    rows[0]["error"] = "<script>alert(1)</script>"
    page = html_report("sess<1>", rows, {"flow run": "brave-fox"})
    assert page.startswith("<!doctype html>") and page.rstrip().endswith("</html>")
    assert "sess&lt;1&gt;" in page and "<script>" not in page and "brave-fox" in page
    assert page.count("<tr>") == 1 + 2 + 1 + len(rows)  # quality header + 2 sequences + stage header + rows
    assert "http" not in page  # no external resources


def test_artifact_keys_are_valid_prefect_keys():
    assert artifact_key("quality", "Lab_Session 01/β") == "quality-lab-session-01"
    assert artifact_key("rerun", "--x--") == "rerun-x"


def test_html_files_named_in_stage_summaries(tmp_path):
    report = tmp_path / "qa.html"
    report.write_text("<html></html>")
    rows = _rows(list(STAGES))
    rows[0]["summary"] = {"report": str(report), "other": str(tmp_path / "missing.html"), "n": 3}
    rows[1]["summary"] = {"again": str(report)}
    assert html_files_named_in(rows) == [report]
    assert json.dumps(rows)  # rows stay JSON-able (they are the flow's result)


def test_quality_rows_are_table_artifact_rows_with_every_sequence_and_no_nan():
    stages = [s for s in STAGES if s != QUALITY_STAGE] + [QUALITY_STAGE]
    rows = _rows(stages, failed={("s2", QUALITY_STAGE)})
    rows[len(stages) - 1]["metrics"]["share"] = float("nan")  # s1's QA row
    table = quality_rows(rows)
    assert [r["sequence"] for r in table] == ["s1", "s2"]
    assert table[0]["status"] == "ran" and table[1]["status"] == "failed"
    assert table[0]["share"] is None and table[1]["share"] is None  # NaN and missing: null, valid JSON
    m = f"m{len(stages) - 1}"
    assert table[0][m] == float(len(stages)) and table[1][m] is None
    json.dumps(table, allow_nan=False)


def test_stage_rows_keep_status_and_error_of_every_stage_task():
    rows = _rows(["ingest", "sync"], seqs=("s1",), failed={("s1", "sync")})
    assert stage_rows(rows) == [
        {"sequence": "s1", "stage": "ingest", "status": "ran", "key": rows[0]["key"][:12], "error": ""},
        {"sequence": "s1", "stage": "sync", "status": "failed", "key": rows[1]["key"][:12], "error": "boom"}]


def test_links_point_to_the_report_file_and_name_a_local_mlflow_run(tmp_path):
    from tasks.mlflow_records import MlflowTarget

    report = tmp_path / "reports" / "s.html"
    md = links_markdown("s", report, MlflowTarget("sqlite:///x/mlflow.db", "abc123"))
    assert f"[HTML report]({report.as_uri()})" in md
    assert "`abc123`" in md and "sqlite:///x/mlflow.db" in md  # no UI link for a local store
    assert "MLflow" not in links_markdown("s", report)
