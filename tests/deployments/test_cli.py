"""The library commands of the CLI (report, evaluate-clicks): what they do on
a workspace that lacks what they need."""

from typer.testing import CliRunner

from deployments.cli import app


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
    assert r.exit_code == 1 and "p_009_index_press_high_right" in r.output and "is not in" in r.output


def test_evaluate_clicks_reports_a_bad_field_with_file_and_line(tmp_path):
    clicks = tmp_path / "clicks.csv"
    clicks.write_text("sequence,frame,camera,finger,u,v\ns,3,2,index,100.5,80.25\ns,4,2,elbow,1,2\n")
    r = CliRunner().invoke(app, ["evaluate-clicks", str(clicks), "-w", str(tmp_path)])
    assert r.exit_code != 0
    assert f"{clicks}:3" in str(r.exception) and "finger" in str(r.exception)
