"""Event-driven intake (deployments/inbox.py SettleTracker, deployments/watcher.py
emit_session_complete / InboxObserver / resolve_claims, deployments/serve.py
process_session_options): a session is announced once, only after the scan's
completeness and settle checks; the process-session trigger starts exactly one
run for it, and a later scan does not start it again."""

from __future__ import annotations

import json
import os
import shutil
import sys
import textwrap
import time
from pathlib import Path

import pytest

from deployments.inbox import Ledger, SettleTracker, find_sessions, session_folder_of
from tiny_session import write_tiny_session

REPO = Path(__file__).resolve().parents[2]


def _age(root: Path, seconds_ago: float = 3600.0) -> None:
    t = time.time() - seconds_ago
    for p in root.rglob("*"):
        os.utime(p, (t, t))


def _files(src: Path) -> list[Path]:
    """The files of a session, COMPLETE last (the rig writer's order)."""
    files = sorted(p for p in src.rglob("*") if p.is_file() and p.name != "COMPLETE")
    return files + [src / "COMPLETE"]


def _copy(src: Path, dst: Path, files: list[Path]) -> None:
    for f in files:
        out = dst / f.relative_to(src)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, out)  # keeps the old mtimes: only sizes and names show the copy


@pytest.fixture
def source(tmp_path) -> Path:
    s = write_tiny_session(tmp_path / "source" / "sess", n_frames=3)
    _age(s)
    return s


# -- the decision, on a fake clock ------------------------------------------------------------


def test_tracker_needs_the_marker_the_files_and_two_equal_looks(source, tmp_path):
    inbox = tmp_path / "inbox"
    d = inbox / "sess"
    files = _files(source)
    _copy(source, d, files[: len(files) // 2])  # half the files, no marker
    tr = SettleTracker(settle_seconds=5.0)
    t = time.time()
    tr.notice(d, t)
    assert tr.due(t + 4.9) == [] and tr.due(t + 5.0) == [d]
    c = tr.check(d, t + 5.0)
    assert not c.ready and "COMPLETE" in c.reason and tr.next_due() is None  # waits for the next file

    _copy(source, d, [source / "COMPLETE"])  # rsync order: the marker before the rest
    tr.notice(d, t + 6)
    c = tr.check(d, t + 11)
    expected = json.loads((source / "COMPLETE").read_text())["files"]
    assert not c.ready and f"of {expected} files present" in c.reason

    _copy(source, d, files[len(files) // 2:-1])  # the rest
    tr.notice(d, t + 12)
    c = tr.check(d, t + 17)
    assert not c.ready and c.reason == "settling" and tr.next_due() == pytest.approx(t + 22)
    c = tr.check(d, t + 22)  # the second look, settle_seconds later, sees the same snapshot
    assert c.ready and c.path == d
    assert tr.next_due() is None and tr.due(t + 1e6) == []  # ready once, then forgotten until a notice


def test_tracker_restarts_the_wait_when_files_change_and_waits_for_young_files(source, tmp_path):
    d = tmp_path / "inbox" / "sess"
    _copy(source, d, _files(source))
    tr = SettleTracker(settle_seconds=5.0)
    t = time.time()
    assert tr.check(d, t).reason == "settling"
    (d / "extra.txt").write_text("late file")  # changed between the two looks (and young)
    c = tr.check(d, t + 5)
    assert not c.ready and c.reason.startswith("a file changed")
    assert tr.next_due() == pytest.approx((d / "extra.txt").stat().st_mtime + 5.0, abs=1e-3)
    _age(d)
    assert tr.check(d, t + 10).reason == "settling"
    assert tr.check(d, t + 15).ready


def test_tracker_skips_what_the_ledger_started(source, tmp_path):
    d = tmp_path / "inbox" / "sess"
    _copy(source, d, _files(source))
    tr = SettleTracker(settle_seconds=0.0, skip=lambda snap: True)
    c = tr.check(d, time.time())
    assert not c.ready and c.reason == "already started"
    with pytest.raises(ValueError, match="settle_seconds"):
        SettleTracker(-1)


def test_session_folder_of_names_the_inbox_child(tmp_path):
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    assert session_folder_of(inbox, inbox / "s1" / "cam-a" / "x.png") == inbox.resolve() / "s1"
    assert session_folder_of(inbox, inbox) is None
    assert session_folder_of(inbox, inbox / ".partial" / "x") is None
    assert session_folder_of(inbox, tmp_path / "elsewhere" / "x") is None


# -- the emitter: ledger claim + one event ----------------------------------------------------


class Recorder:
    """Stands in for `prefect.events.emit_event`: keeps the keyword arguments."""

    def __init__(self):
        self.events: list[dict] = []

    def __call__(self, **kw):
        self.events.append(kw)


def test_emit_refuses_a_session_that_is_not_ready(source, tmp_path):
    from deployments.inbox import Candidate, snapshot
    from deployments.watcher import emit_session_complete

    c = Candidate(source, snapshot(source), False, "no COMPLETE marker yet")
    rec = Recorder()
    with pytest.raises(ValueError, match="not ready"):
        emit_session_complete(c, tmp_path / "ws", emit=rec, lookup=lambda sid, key: None)
    assert rec.events == [] and not Ledger(tmp_path / "ws").entries()


def test_observer_announces_a_copied_session_once_and_a_half_copied_one_never(source, tmp_path):
    from deployments.names import SESSION_COMPLETE_EVENT, WORKSPACE_LABEL
    from deployments.watcher import InboxObserver, session_event_id

    inbox, ws = tmp_path / "inbox", tmp_path / "ws"
    inbox.mkdir()
    rec = Recorder()
    obs = InboxObserver(inbox, ws, settle_seconds=0.5, emit=rec, lookup=lambda sid, key: None,
                        adopt_within_s=None).start()
    try:
        files = _files(source)
        half = inbox / "half"
        _copy(source, half, [files[-1]] + files[:3])  # the marker and three files: still being copied
        d = inbox / "sess"
        _copy(source, d, files)
        deadline = time.monotonic() + 20
        while not rec.events and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(2.0)  # four settle periods more: nothing else may come
    finally:
        obs.stop()
    assert len(rec.events) == 1, rec.events
    (ev,) = rec.events
    entry = Ledger(ws).entries()
    assert len(entry) == 1 and entry[0].claimed and entry[0].session_dir == str(d.resolve())
    sid, key = entry[0].session_id, entry[0].content_key
    assert ev["event"] == SESSION_COMPLETE_EVENT and ev["id"] == session_event_id(ws, sid, key)
    assert ev["payload"]["session_dir"] == str(d.resolve()) and ev["payload"]["content_key"] == key
    assert ev["resource"][WORKSPACE_LABEL] == str(ws.resolve()) and ev["resource"]["prefect.resource.id"].endswith(sid)
    assert entry[0].event_id == str(ev["id"])
    # the scan sees the claim: no second start by the polling fallback; the half-copied one still waits
    found = find_sessions(inbox, 0.0, skip=Ledger(ws).is_started)
    assert [(c.path.name, c.ready) for c in found] == [("half", False)]

    # a restarted observer looks at the folders already there: the claimed one is not announced again
    obs = InboxObserver(inbox, ws, settle_seconds=0.2, emit=rec, lookup=lambda sid, key: None,
                        adopt_within_s=None).start()
    try:
        time.sleep(1.5)
    finally:
        obs.stop()
    assert len(rec.events) == 1


def test_changed_content_is_announced_again(source, tmp_path):
    from deployments.inbox import Candidate, snapshot
    from deployments.watcher import emit_session_complete

    d = tmp_path / "inbox" / "sess"
    _copy(source, d, _files(source))
    ws = tmp_path / "ws"
    rec = Recorder()
    none = lambda sid, key: None  # noqa: E731
    assert emit_session_complete(Candidate(d, snapshot(d), True), ws, emit=rec, lookup=none)["action"] == "announced"
    assert emit_session_complete(Candidate(d, snapshot(d), True), ws, emit=rec,
                                 lookup=none)["action"] == "already started"
    victim = next(p for p in sorted(d.rglob("*.png")))
    victim.write_bytes(victim.read_bytes()[::-1])  # same size, new bytes: new content
    assert emit_session_complete(Candidate(d, snapshot(d), True), ws, emit=rec, lookup=none)["action"] == "announced"
    assert len(rec.events) == 2 and rec.events[0]["payload"]["content_key"] != rec.events[1]["payload"]["content_key"]


# -- on a real Prefect server: the trigger starts exactly one run ------------------------------


SERVE_STAND_IN = textwrap.dedent('''
    """A stand-in process-session deployment with production's options
    (deployments.serve.process_session_options), production's observer
    (deployments.serve.start_intake) and production's first step
    (flows.intake.duplicate_state)."""
    import sys, time
    from pathlib import Path

    from prefect import flow, serve

    from deployments.serve import ServiceSettings, process_session_options, start_intake
    from flows.intake import duplicate_state


    @flow(name="process-session")
    def stand_in(session_dir: str, workspace: str, config: dict | None = None, content_key: str | None = None):
        if (duplicate := duplicate_state(session_dir, content_key)) is not None:
            return duplicate
        time.sleep(1.0)
        return session_dir


    if __name__ == "__main__":
        s = ServiceSettings(Path(sys.argv[1]), Path(sys.argv[2]), settle_s=float(sys.argv[3]),
                            max_runs=int(sys.argv[4]), events=True)
        observer = start_intake(s)
        serve(stand_in.to_deployment(name="egopressure", parameters={"workspace": str(s.workspace.resolve())},
                                     **process_session_options(s)), limit=8)
''')


def serve_stand_in(root: Path, inbox: Path, ws: Path, settle: float, max_runs: int, env: dict):
    """`SERVE_STAND_IN` in a subprocess (its own process group); returns once
    the deployment exists."""
    from deployments import prefect_api as api
    from deployments.names import PROCESS_DEPLOYMENT
    from services import Service, _spawn

    script = root / "serve_stand_in.py"
    script.write_text(SERVE_STAND_IN)
    log = root / "serve-stand-in.log"
    env = {**env, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "PREFECT_RUNNER_POLL_FREQUENCY": "1"}
    proc = _spawn("stand-in", [sys.executable, str(script), str(inbox), str(ws), str(settle), str(max_runs)], log, env)
    svc = Service("stand-in runner", proc, "", log, env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if not svc.alive():
            raise RuntimeError(f"stand-in runner exited:\n{svc.tail()}")
        try:
            if api.deployment_exists(PROCESS_DEPLOYMENT) and "being served" in log.read_text(errors="replace"):
                return svc
        except Exception:  # noqa: BLE001  (the server is still answering the registration)
            pass
        time.sleep(0.5)
    svc.stop()
    raise TimeoutError(f"stand-in deployment not served after 120 s:\n{svc.tail()}")


def _wait_terminal(deployment_id, n: int, runner, timeout_s: float = 90.0) -> list:
    """The deployment's runs once there are `n` and all are terminal."""
    from deployments import prefect_api as api

    deadline = time.monotonic() + timeout_s
    runs = []
    while time.monotonic() < deadline:
        runs = deployment_runs(deployment_id)
        if len(runs) >= n and all(r.state and r.state.type.value in api.TERMINAL for r in runs):
            return runs
        time.sleep(1.0)
    raise AssertionError(f"expected {n} terminal runs, got {[(r.name, r.state) for r in runs]}:\n{runner.tail()}")


def deployment_runs(deployment_id) -> list:
    """Every flow run of one deployment (the session's server holds other tests' runs too)."""
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterDeploymentId

    from deployments import prefect_api as api

    with api.client() as c:
        return c.read_flow_runs(flow_run_filter=FlowRunFilter(deployment_id=FlowRunFilterDeploymentId(
            any_=[deployment_id])))


@pytest.fixture
def served(prefect_server, tmp_path):
    """`serve_stand_in` on an empty inbox: (inbox, workspace, runner, the
    process-session deployment); stopped, and the deployment deleted, after
    the test (the session-wide server outlives it)."""
    from deployments import prefect_api as api
    from deployments.names import PROCESS_DEPLOYMENT

    inbox, ws = tmp_path / "inbox", tmp_path / "ws"
    inbox.mkdir()
    runner = serve_stand_in(tmp_path, inbox, ws, settle=1.0, max_runs=2, env=prefect_server.env)
    try:
        with api.client() as c:
            dep = c.read_deployment_by_name(PROCESS_DEPLOYMENT)
        yield inbox, ws, runner, dep
    finally:
        runner.stop()
        with api.client() as c:
            c.delete_deployment(c.read_deployment_by_name(PROCESS_DEPLOYMENT).id)


@pytest.mark.services
@pytest.mark.slow
def test_a_session_copied_into_the_inbox_starts_one_run_through_the_trigger(served, source):
    from deployments import prefect_api as api
    from deployments.names import PROCESS_DEPLOYMENT
    from deployments.watcher import inbox_watcher

    inbox, ws, runner, dep = served
    files = _files(source)
    d = inbox / "sess"
    _copy(source, d, [files[-1]] + files[:3])  # half-copied: marker first, files missing
    time.sleep(4.0)  # four settle periods: the observer must not announce it
    assert deployment_runs(dep.id) == []
    assert Ledger(ws).entries() == []
    _copy(source, d, files[3:-1])
    deadline = time.monotonic() + 90
    runs = []
    while time.monotonic() < deadline:
        runs = deployment_runs(dep.id)
        if runs and all(r.state and r.state.type.value in api.TERMINAL for r in runs):
            break
        time.sleep(1.0)
    assert len(runs) == 1, (runs, runner.tail())
    (fr,) = runs
    assert fr.deployment_id == dep.id and fr.state.name == "Completed", (fr.state, runner.tail())
    assert fr.parameters["session_dir"] == str(d.resolve())
    # the observer adopted it: ledger entry with the run, the run with the inbox name and tags
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and Ledger(ws).entries()[0].claimed:
        time.sleep(0.5)
    (entry,) = Ledger(ws).entries()
    assert entry.flow_run_id == str(fr.id), runner.tail()
    fr = api.read_flow_run(fr.id)
    assert {f"session:{entry.session_id}", f"content:{entry.content_key[:12]}", "inbox"} <= set(fr.tags)

    # the polling fallback scans the same inbox: nothing started again
    rows = inbox_watcher(str(inbox), str(ws), settle_seconds=0.5, deployment=PROCESS_DEPLOYMENT)
    assert [r["action"] for r in rows if r["folder"] == "sess"] in ([], ["already started"]), rows
    time.sleep(2.0)
    assert [r.id for r in deployment_runs(dep.id)] == [fr.id]


@pytest.mark.services
@pytest.mark.slow
def test_an_event_delivered_after_the_fallback_started_the_run_processes_nothing_twice(served, source, tmp_path):
    """The race of a Prefect server restart (docs/operations.md): the watcher's
    fallback started the session's run because its event went unanswered, and
    the events worker delivers the event later. The trigger creates a second
    run; it must end at once as Cancelled, naming the first, which completes."""
    from deployments.inbox import Candidate, snapshot
    from deployments.names import PROCESS_DEPLOYMENT
    from deployments.watcher import _identify, _start_run, emit_session_complete

    inbox, ws, runner, dep = served
    d = tmp_path / "delivered" / "sess"  # not in the observed inbox: the test plays both paths
    shutil.copytree(source, d)
    cand = Candidate(d, snapshot(d), True)
    sid, key = _identify(cand, Ledger(ws))
    first = _start_run(d, sid, key, str(ws), None, PROCESS_DEPLOYMENT)  # the fallback's run
    # the late event: emitted as the observer does, its API look-up having missed the run (server down).
    # It goes through this process's EventsWorker, which keeps the API URL it was created with: after a
    # test against a server of its own (test_automations.py), start a fresh one for this server
    from prefect.events.worker import EventsWorker

    EventsWorker.drain_all(timeout=10, at_exit=False)
    row = emit_session_complete(cand, ws, lookup=lambda *_: None)
    assert row["action"] == "announced"
    runs = _wait_terminal(dep.id, 2, runner)
    assert len(runs) == 2, [(r.name, r.state) for r in runs]
    by_id = {str(r.id): r for r in runs}
    done = by_id.pop(str(first.id))
    (late,) = by_id.values()
    assert done.state.name == "Completed", (done.state, runner.tail())
    assert late.state.is_cancelled(), (late.state, runner.tail())
    assert late.parameters["content_key"] == key and late.parameters["session_dir"] == str(d.resolve())
    assert str(first.id) in late.state.message and "duplicate intake" in late.state.message

    # a run started by hand (no content key) of the same folder is not an intake run: it runs
    from prefect.deployments import run_deployment

    by_hand = run_deployment(PROCESS_DEPLOYMENT, parameters={"session_dir": str(d.resolve()),
                                                             "workspace": str(ws.resolve())}, timeout=0)
    runs = _wait_terminal(dep.id, 3, runner)
    assert next(r for r in runs if r.id == by_hand.id).state.name == "Completed"
