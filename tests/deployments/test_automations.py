"""Failure handling by Prefect automations (deployments/automations.py),
against a real Prefect server on 127.0.0.1 of this module's own (its
automations must not touch other tests' runs):

- applying the automations twice (and after a duplicate such as
  `prefect automation create` leaves) still gives exactly two;
- a flow run that fails is reported to a webhook (an HTTP receiver this test
  runs), naming the run, its state, its message and its UI link;
- a served deployment's flow run that keeps sending heartbeats stays Running
  past the zombie window, and once its runner and its process are SIGKILLed
  (nobody left to report) the automation marks it Crashed.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from deployments import automations as auto

ROOT = Path(__file__).resolve().parents[2]

FLOWS = textwrap.dedent('''
    """Flows the automation tests run in subprocesses."""
    import os, sys, time
    from pathlib import Path
    from prefect import flow
    from prefect.runtime import flow_run

    @flow(name="doomed")
    def doomed(marker: str) -> None:
        print("flow-run-id", flow_run.id, flush=True)
        raise RuntimeError(f"deliberate failure {marker}")

    @flow(name="long-sleeper")
    def long_sleeper(pid_file: str) -> None:
        Path(pid_file).write_text(str(os.getpid()))
        time.sleep(600)

    if __name__ == "__main__":
        if sys.argv[1] == "fail":
            doomed(sys.argv[2], return_state=True)
        else:
            long_sleeper.serve(name="zombie-test")
''')


# -- no server


def test_the_file_is_what_the_code_builds():
    assert auto.DEFAULT_FILE.read_text() == auto.render_file(), \
        "infra/automations.yaml is stale: run `python -m deployments.automations write`"
    (loaded,) = auto.load_file(auto.DEFAULT_FILE)
    built = auto.zombie_automation()
    assert loaded.model_dump() == built.model_dump()  # python mode: set fields (after, expect) compare as sets
    assert loaded.trigger.posture == "Proactive" and loaded.trigger.within.total_seconds() == auto.ZOMBIE_WITHIN_SECONDS
    assert loaded.actions[0].state.value == "CRASHED"


def test_bad_settings_are_named(tmp_path):
    with pytest.raises(ValueError, match="PREFECT_FLOWS_HEARTBEAT_FREQUENCY must be >= 30"):
        auto.heartbeat_env(5)
    assert auto.heartbeat_env(30) == {"PREFECT_FLOWS_HEARTBEAT_FREQUENCY": "30"}
    with pytest.raises(ValueError, match="within_s=30 s must exceed the heartbeat interval 30 s"):
        auto.zombie_automation(within_s=30, heartbeat_s=30)
    with pytest.raises(ValueError, match="EGOPRESSURE_WEBHOOK_URL"):
        auto.save_webhook_block("hooks.example.org/x")
    bad = tmp_path / "automations.yaml"
    bad.write_text("automations:\n- name: x\n  trigger: {type: event, posture: Sideways}\n  actions: []\n")
    with pytest.raises(ValueError, match=r"(?s)automations\.yaml: automations\[0\]: .*trigger.event.posture"):
        auto.load_file(bad)
    bad.write_text("- just a list\n")
    with pytest.raises(ValueError, match="expected a mapping with an 'automations' list"):
        auto.load_file(bad)


def test_apply_without_a_server_says_so(monkeypatch, capsys):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with temporary_settings(updates={PREFECT_API_URL: None}):
        assert auto.main(["apply"]) == 1
    assert "PREFECT_API_URL is not set" in capsys.readouterr().err


# -- a real server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    from prefect.settings import PREFECT_API_URL, temporary_settings
    from services import start_prefect_server

    svc = start_prefect_server(tmp_path_factory.mktemp("automations-prefect"))
    try:
        with temporary_settings({PREFECT_API_URL: svc.env["PREFECT_API_URL"]}):
            yield svc
    finally:
        svc.stop()


@pytest.fixture
def flows_file(tmp_path) -> Path:
    path = tmp_path / "automation_flows.py"
    path.write_text(FLOWS)
    return path


def _ours() -> dict[str, int]:
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as c:
        names = [a.name for a in c.read_automations()]
    return {n: names.count(n) for n in (auto.ZOMBIE_AUTOMATION, auto.NOTIFY_AUTOMATION)}


def _state(flow_run_id: str):
    from deployments import prefect_api

    return prefect_api.read_flow_run(flow_run_id).state


@pytest.mark.services
@pytest.mark.slow
def test_applied_twice_still_two_and_a_failed_run_is_notified(server, flows_file):
    from prefect.client.orchestration import get_client
    from services import WebhookReceiver

    from deployments import prefect_api

    with WebhookReceiver() as hook:
        first = auto.apply(hook.url)
        assert [line.split(":")[1].split()[0] for line in first] == ["created", "created"]
        with get_client(sync_client=True) as c:  # what `prefect automation create --from-file` would add
            c.create_automation(auto.load_file()[0])
        assert _ours() == {auto.ZOMBIE_AUTOMATION: 2, auto.NOTIFY_AUTOMATION: 1}
        second = auto.apply(hook.url)
        assert "updated, 1 duplicates removed" in second[0] and ": updated (" in second[1]
        assert _ours() == {auto.ZOMBIE_AUTOMATION: 1, auto.NOTIFY_AUTOMATION: 1}

        marker = f"m{os.getpid()}x{int(time.time())}"
        out = subprocess.run([sys.executable, str(flows_file), "fail", marker], cwd=flows_file.parent,
                             env={**os.environ, **server.env}, capture_output=True, text=True, timeout=180)
        ids = [ln.split()[-1] for ln in out.stdout.splitlines() if ln.startswith("flow-run-id")]
        assert ids, f"the failing flow did not start:\n{out.stdout}\n{out.stderr}"
        run_id = ids[0]
        assert _state(run_id).type.value == "FAILED"
        req = hook.wait_for(lambda r: run_id in r["body"], timeout=90)
        assert req is not None, f"no notification for flow run {run_id}; received {hook.requests}\n{server.tail()}"
        note = req["json"]
        assert req["method"] == "POST" and set(note) == {"subject", "body"}
        run = prefect_api.read_flow_run(run_id)
        assert note["subject"] == f"EgoPressure: flow run {run.name} Failed"
        body = note["body"]
        assert f"Flow run {run.name} (flow doomed, id {run_id}) entered state Failed." in body
        assert f"deliberate failure {marker}" in body
        assert f"Run: {server.url}/runs/flow-run/{run_id}" in body

        # without a webhook URL: no notification automation, and a line saying so
        lines = auto.apply(None)
        assert "no webhook URL" in lines[1] and "1 earlier notification automation removed" in lines[1]
        assert _ours() == {auto.ZOMBIE_AUTOMATION: 1, auto.NOTIFY_AUTOMATION: 0}


def _wait_state(run_id: str, types: set[str], timeout: float, while_: str | None = None):
    """Poll the run until its state type is in `types`; with `while_`, fail
    as soon as it leaves that state type."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = _state(run_id)
        if st is not None and st.type.value in types:
            return st
        if while_ and st is not None and st.type.value != while_:
            pytest.fail(f"flow run {run_id} left {while_} early: {st.name} {st.message!r}")
        time.sleep(1)
    return _state(run_id)


@pytest.mark.services
@pytest.mark.slow
def test_a_killed_deployment_run_is_marked_crashed(server, flows_file, tmp_path):
    from prefect.deployments import run_deployment
    from services import Service, _spawn

    within = 45  # > one heartbeat (30 s, Prefect's minimum); the service uses ZOMBIE_WITHIN_SECONDS
    lines = auto.apply(None, within_s=within)
    assert lines[0].startswith(f"automation {auto.ZOMBIE_AUTOMATION}: ")
    env = {**server.env, **auto.heartbeat_env(), "PREFECT_RUNNER_POLL_FREQUENCY": "2"}
    log = tmp_path / "runner.log"
    runner = Service("runner", _spawn("runner", [sys.executable, str(flows_file), "serve"], log, env),
                     "", log)
    pid_file = tmp_path / "flow.pid"
    flow_pid = None
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                fr = run_deployment("long-sleeper/zombie-test", parameters={"pid_file": str(pid_file)}, timeout=0)
                break
            except Exception:  # noqa: BLE001  (the runner has not registered the deployment yet)
                assert runner.alive() and time.monotonic() < deadline, f"no deployment:\n{runner.tail()}"
                time.sleep(1)
        run_id = str(fr.id)
        st = _wait_state(run_id, {"RUNNING"}, 120)
        assert st.type.value == "RUNNING", f"never ran: {st}\n{runner.tail()}"
        # alive and heartbeating: still Running well past the zombie window
        st = _wait_state(run_id, set(), within + 15, while_="RUNNING")
        assert st.type.value == "RUNNING"
        flow_pid = int(pid_file.read_text())
        runner.kill()  # SIGKILL the runner first, so nobody is left to report the crash ...
        os.kill(flow_pid, signal.SIGKILL)  # ... then the flow run's own process (a session of its own)
        killed = time.monotonic()
        assert _state(run_id).type.value == "RUNNING"
        st = _wait_state(run_id, {"CRASHED", "FAILED", "COMPLETED", "CANCELLED"}, within + 60)
        assert st.type.value == "CRASHED", f"not crashed {time.monotonic() - killed:.0f} s after the kill: {st}"
        assert st.message == auto.CRASH_MESSAGE.format(within=within)
    finally:
        runner.kill()
        if flow_pid is not None:
            try:
                os.kill(flow_pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_make_serve_runs_apply_with_the_webhook_option_or_without():
    from deployments.service import StartOptions, automations_command

    o = StartOptions(Path("inbox"), Path("ws"))
    assert automations_command(o)[-2:] == ["deployments.automations", "apply"]
    o.webhook_url = "http://127.0.0.1:9/hook"
    assert automations_command(o)[-3:] == ["apply", "--webhook-url", "http://127.0.0.1:9/hook"]


@pytest.mark.services
@pytest.mark.slow
def test_make_serve_path_creates_them_once(server, tmp_path):
    from deployments.service import Service, StartOptions, apply_automations

    svc = Service(tmp_path / "run")
    env = {**server.env, auto.WEBHOOK_ENV: "http://127.0.0.1:9/ignored"}  # the option decides, not a stray env
    o = StartOptions(tmp_path / "inbox", tmp_path / "ws", webhook_url="http://127.0.0.1:9/hook")
    for _ in range(2):  # `make serve` twice on one workspace
        lines = apply_automations(svc, o, env)
        assert len(lines) == 2 and "-> http://127.0.0.1:9/hook" in lines[1], lines
    assert _ours() == {auto.ZOMBIE_AUTOMATION: 1, auto.NOTIFY_AUTOMATION: 1}
    assert "automation egopressure-crash-zombie-flow-runs" in (svc.log_dir / "automations.log").read_text()
    o.webhook_url = None
    lines = apply_automations(svc, o, env)
    assert lines[1].startswith("no webhook URL (--webhook-url / EGOPRESSURE_WEBHOOK_URL): no failure notifications")
    assert _ours() == {auto.ZOMBIE_AUTOMATION: 1, auto.NOTIFY_AUTOMATION: 0}
