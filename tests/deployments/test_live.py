"""The live table of sequences x stages (deployments/live.py): the board from
task-run states and progress artifacts, and, against a real Prefect server,
a flow's stage tasks seen running with their frame progress, then ran or failed."""

from __future__ import annotations

import contextvars
import io
import threading
import time
from datetime import datetime, timedelta, timezone
from types import SimpleNamespace

import pytest
from rich.console import Console

from deployments.live import Board, LiveProgress, RunSource, poll_once, session_plan, split_task_run_name, task_status
from egopressure.stages.registry import STAGES
from tasks.progress_artifacts import ProgressArtifact, parse_progress_text, progress_key, progress_text

T0 = datetime(2026, 1, 1, tzinfo=timezone.utc)


def _run(name, type_, state_name, t=0.0, id_=None):
    state = SimpleNamespace(type=SimpleNamespace(value=type_), name=state_name, timestamp=T0 + timedelta(seconds=t))
    return SimpleNamespace(name=name, state=state, id=id_ or f"id-{name}-{t}")


def test_task_run_names_and_states_map_to_cells():
    assert split_task_run_name("init-lab-01/p_001_press_palm_low_right") == ("init", "lab-01/p_001_press_palm_low_right")
    assert split_task_run_name("start-session-x") is None  # not a stage task
    assert split_task_run_name("init-noslash") is None
    assert task_status("COMPLETED", "Cached") == "cached"
    assert task_status("COMPLETED", "Completed") == "ran"
    assert task_status("SCHEDULED", "AwaitingRetry") == "retrying"
    assert task_status("CRASHED", "Crashed") == "failed"
    assert task_status("PENDING", "Pending") == "pending"
    assert parse_progress_text(progress_text("init frames", 12, 46)) == ("init frames", 12, 46)
    assert parse_progress_text("no progress here") is None


def test_board_shows_progress_of_running_stages_and_keeps_the_latest_task_run():
    board = Board(plan={"s/cal": ["ingest", "calibration"], "s/press": ["ingest", "pose"]})
    running = _run("pose-s/press", "RUNNING", "Running", t=5, id_="tr-pose")
    changed = board.update([_run("ingest-s/cal", "COMPLETED", "Cached", t=1), running],
                           [SimpleNamespace(task_run_id="tr-pose", description="pose frames: 12/46")])
    assert set(changed) == {("s/cal", "ingest", "cached"), ("s/press", "pose", "running")}
    assert board.cells[("s/press", "pose")].text() == "running 12/46"
    # an older task run of the same cell (an earlier run of the command) does not overwrite it
    assert board.update([_run("pose-s/press", "FAILED", "Failed", t=2)]) == []
    assert board.cells[("s/press", "pose")].status == "running"
    assert board.update([_run("pose-s/press", "COMPLETED", "Completed", t=9)]) == [("s/press", "pose", "ran")]
    assert board.cells[("s/press", "pose")].text() == "ran"
    assert board.counts() == {"cached": 1, "pending": 2, "ran": 1}

    out = io.StringIO()
    Console(file=out, width=200).print(board.table("process s"))
    text = out.getvalue()
    assert "(session s)" in text and "cal" in text and "press" in text
    cal_row = next(line for line in text.splitlines() if " cal " in line)
    assert cal_row.count(" - ") == len(STAGES) - 2  # only ingest and calibration apply to it


def test_session_plan_has_calibration_only_on_calibration_sequences(sim_session_dir):
    plan = session_plan([sim_session_dir])
    cal = [q for q in plan if "calibration" in q]
    assert cal and len(plan) > len(cal)
    assert list(plan)[0] in cal  # calibration sequences first, as they run
    for q, stages in plan.items():
        assert ("calibration" in stages) == (q in cal)
        assert ("pose" in stages) == (q not in cal)
        assert stages == [s for s in STAGES if s in stages]  # pipeline order


def test_run_source_wants_a_tag_or_a_root():
    with pytest.raises(ValueError):
        RunSource()
    with pytest.raises(ValueError):
        RunSource(tag="a", root="b")


@pytest.mark.services
def test_live_board_follows_a_flow_through_the_api(prefect_server):
    """A process-session flow whose two stage tasks report progress: the board
    (polled through the real API, by tag) shows one running with its units,
    then one ran and one failed; the non-terminal console prints one line per
    change; a board that follows the flow run as root sees the same."""
    from prefect import flow, tags, task
    from prefect.events.worker import EventsWorker

    # Task runs reach the server as events, through a process-wide EventsWorker that keeps the API URL it
    # was created with (its cache key has none): after a test that ran flows against a server of its own
    # (tests/deployments/test_automations.py), events would go there. Start a fresh one for this server.
    EventsWorker.drain_all(timeout=10, at_exit=False)
    gate = threading.Event()

    @task(task_run_name="{stage}-{sequence}")
    def stage_task(stage: str, sequence: str, fail: bool = False) -> None:
        art = ProgressArtifact(progress_key(stage, sequence), strip_prefix=stage, min_interval_s=0.0)
        art.advance(f"{stage}/frames", 3, 10)
        assert gate.wait(240)
        art.advance(f"{stage}/frames", 10, 10)
        if fail:
            raise RuntimeError("boom")

    @flow(name="process-session")
    def fake_process_session() -> str:
        from prefect.context import FlowRunContext

        a = stage_task.submit("init", "sess/press")
        b = stage_task.submit("pose", "sess/press", fail=True)
        a.wait(), b.wait()
        return str(FlowRunContext.get().flow_run.id)

    out = io.StringIO()
    console = Console(file=out, width=200, force_terminal=False)
    plan = {"sess/press": ["init", "pose"]}
    box = {}
    with LiveProgress(console, "test", plan=plan, interval_s=0.3) as live:
        def go():
            with tags(live.tag):
                try:
                    box["id"] = fake_process_session(return_state=True).state_details.flow_run_id
                except BaseException as exc:  # noqa: BLE001
                    box["error"] = exc

        t = threading.Thread(target=contextvars.copy_context().run, args=(go,))  # the server's settings
        t.start()
        deadline = time.monotonic() + 180  # a busy server records task runs late (its event pipeline)
        while live.board.cells.get(("sess/press", "init")) is None or \
                live.board.cells[("sess/press", "init")].text() != "running 3/10":
            assert time.monotonic() < deadline, (live.board.cells, live.errors)
            time.sleep(0.2)
        gate.set()
        t.join(120)
        deadline = time.monotonic() + 120
        while {c.status for c in live.board.cells.values()} != {"ran", "failed"}:
            assert time.monotonic() < deadline, live.board.cells
            time.sleep(0.3)
    assert live.board.cells[("sess/press", "init")].status == "ran"
    assert live.board.cells[("sess/press", "pose")].status == "failed"
    lines = out.getvalue().splitlines()
    assert any("running" in line and "init" in line and "sess/press" in line for line in lines), lines
    assert any("failed" in line and "pose" in line for line in lines), lines

    from prefect.client.orchestration import get_client

    root = Board(plan=plan)
    with get_client(sync_client=True) as client:
        poll_once(root, RunSource(root=str(box["id"])), client)
    assert {k: c.status for k, c in root.cells.items()} == {("sess/press", "init"): "ran",
                                                           ("sess/press", "pose"): "failed"}
