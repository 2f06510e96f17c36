"""The process-session deployment's concurrency limit (deployments/serve.py
process_session_options: limit N, collision strategy ENQUEUE) on a real Prefect
server, and the backfill that relies on it (deployments/service_flows.py):
runs beyond the limit wait as Scheduled and start when a slot frees; never
more than N Running at once; all complete."""

from __future__ import annotations

import json
import os
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.services, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]

SERVER_ENV = {
    # the server's retry delay for a run that found no slot (30 s by default)
    "PREFECT_SERVER_DEPLOYMENTS_CONCURRENCY_SLOT_WAIT_SECONDS": "1",
    # what `make serve` / compose should set: leases survive a server restart (docs/operations.md)
    "PREFECT_SERVER_CONCURRENCY_LEASE_STORAGE": "prefect.server.concurrency.lease_storage.filesystem",
}

STAND_IN = textwrap.dedent('''
    """process-session with production's deployment options, doing 1.5 s of
    nothing (it fails for a session folder holding a FAIL file)."""
    import sys, time
    from pathlib import Path

    from prefect import flow, serve

    from deployments.serve import ServiceSettings, process_session_options


    @flow(name="process-session")
    def stand_in(session_dir: str, workspace: str, config: dict | None = None) -> str:
        time.sleep(1.5)
        if (Path(session_dir) / "FAIL").exists():
            raise RuntimeError(f"{session_dir}: told to fail")
        return session_dir


    if __name__ == "__main__":
        s = ServiceSettings(Path(sys.argv[1]), Path(sys.argv[2]), max_runs=int(sys.argv[3]), events=False)
        serve(stand_in.to_deployment(name="egopressure", parameters={"workspace": str(s.workspace.resolve())},
                                     **process_session_options(s)), limit=8)
''')


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A Prefect server of its own (SERVER_ENV), this process's client pointed at it."""
    from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings

    from services import start_prefect_server

    home = tmp_path_factory.mktemp("prefect-concurrency")
    keys = [*SERVER_ENV, "PREFECT_API_URL", "PREFECT_HOME", "PREFECT_UI_API_URL", "PREFECT_SERVER_API_HOST",
            "PREFECT_SERVER_API_PORT"]
    saved = {k: os.environ.get(k) for k in keys}
    os.environ.update(SERVER_ENV)
    os.environ.pop("PREFECT_API_URL", None)
    try:
        svc = start_prefect_server(home)
        os.environ.update(svc.env)
        with temporary_settings({PREFECT_API_URL: svc.env["PREFECT_API_URL"], PREFECT_HOME: str(home)}):
            yield svc
    finally:
        if "svc" in locals():
            svc.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(scope="module")
def served(server, tmp_path_factory):
    """The stand-in process-session deployment, limit 1, served in a subprocess."""
    from deployments import prefect_api as api
    from deployments.names import PROCESS_DEPLOYMENT
    from services import Service, _spawn

    root = tmp_path_factory.mktemp("served")
    (root / "stand_in.py").write_text(STAND_IN)
    log = root / "serve.log"
    env = {**server.env, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "PREFECT_RUNNER_POLL_FREQUENCY": "1"}
    proc = _spawn("stand-in", [sys.executable, str(root / "stand_in.py"), str(root / "inbox"), str(root / "ws"), "1"],
                  log, env)
    svc = Service("stand-in runner", proc, "", log, env)
    try:
        deadline = time.monotonic() + 120
        while "being served" not in log.read_text(errors="replace") or not api.deployment_exists(PROCESS_DEPLOYMENT):
            if not svc.alive() or time.monotonic() > deadline:
                raise RuntimeError(f"stand-in deployment not served:\n{svc.tail()}")
            time.sleep(0.5)
        yield svc
    finally:
        svc.stop()


def _running_intervals(runs) -> list[tuple]:
    return sorted((r.start_time, r.end_time) for r in runs)


def _assert_never_two_running(runs) -> None:
    iv = _running_intervals(runs)
    assert all(a_end <= b_start for (_, a_end), (b_start, _) in zip(iv, iv[1:])), iv


def _waited_for_a_slot(run_id) -> bool:
    from deployments import prefect_api as api

    with api.client() as c:
        return any(s.name == "AwaitingConcurrencySlot" for s in c.read_flow_run_states(run_id))


def test_limit_one_enqueue_runs_three_one_at_a_time(served):
    from prefect.deployments import run_deployment

    from deployments import prefect_api as api
    from deployments.names import PROCESS_DEPLOYMENT

    with api.client() as c:
        dep = c.read_deployment_by_name(PROCESS_DEPLOYMENT)
    assert dep.global_concurrency_limit.limit == 1
    assert dep.concurrency_options.collision_strategy.value == "ENQUEUE"
    runs = [run_deployment(PROCESS_DEPLOYMENT, parameters={"session_dir": f"/nowhere/s{i}"}, timeout=0)
            for i in range(3)]
    done = api.wait_for_flow_runs([r.id for r in runs], timeout=180, poll=0.5)
    assert [r.state.name for r in done] == ["Completed"] * 3, (done, served.tail())
    _assert_never_two_running(done)
    assert sum(_waited_for_a_slot(r.id) for r in done) >= 2  # the server queued them, not chance
    with api.client() as c:
        assert c.read_deployment_by_name(PROCESS_DEPLOYMENT).global_concurrency_limit.active_slots == 0


def test_backfill_submits_all_at_once_waits_for_all_and_reports_the_failed(served, tmp_path):
    from deployments import prefect_api as api
    from deployments.names import PROCESS_DEPLOYMENT
    from deployments.service_flows import backfill

    sessions = []
    for sid in ("bf-1", "bf-2", "bf-3"):
        d = tmp_path / sid
        d.mkdir()
        (d / "session.json").write_text(json.dumps({"session": sid, "sequences": []}))
        sessions.append(str(d))
    (tmp_path / "bf-2" / "FAIL").write_text("")
    t0 = time.time()
    with pytest.raises(RuntimeError) as err:
        backfill(str(tmp_path / "ws"), sessions=sessions, deployment=PROCESS_DEPLOYMENT)
    msg = str(err.value)
    assert "1 of 3 run(s) did not complete" in msg and "bf-2" in msg and "told to fail" in msg, msg
    assert time.time() - t0 < 150
    (fill,) = [r for r in api.flow_runs(flow_name="backfill") if r.state.name == "Failed"]
    children = api.child_flow_runs(fill.id)
    assert sorted(api.tag_value(c.tags, "session")[0] for c in children) == ["bf-1", "bf-2", "bf-3"]
    assert all("backfill" in c.tags for c in children)
    states = {api.tag_value(c.tags, "session")[0]: c.state.name for c in children}
    assert states == {"bf-1": "Completed", "bf-2": "Failed", "bf-3": "Completed"}
    # submitted at once: every run existed before the first one finished
    first_end = min(c.end_time for c in children)
    assert all(c.created <= first_end for c in children)
    _assert_never_two_running(children)
    arts = {a.key: a.data for a in api.artifacts(fill.id)}
    (table,) = [v for k, v in arts.items() if k and k.startswith("backfill-")]
    assert "bf-2" in table and "Failed" in table and table.count("Completed") == 2
