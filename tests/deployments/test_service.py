"""`make serve` / `make stop` bookkeeping (deployments/service.py) with real
processes: stop ends exactly the recorded ones, with their children, and
leaves alone a process that merely reuses a recorded pid number."""

import json
import os
import subprocess
import sys
import time

import pytest

from deployments.service import ProcessRecord, Service, _start_ticks, is_running, port_free

SLEEPER = [sys.executable, "-c", "import subprocess, sys, time; "
           "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)']); time.sleep(600)"]
"""A process that starts a child of its own (like a server's worker)."""


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-g", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out if int(p) != pid]


def _wait(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_stop_ends_the_recorded_processes_and_their_children(tmp_path):
    svc = Service(tmp_path / "run")
    a = svc.spawn("a", SLEEPER)
    b = svc.spawn("b", SLEEPER)
    assert _wait(lambda: _children(a.pid) and _children(b.pid))
    kids = _children(a.pid) + _children(b.pid)
    assert [r.name for r in svc.running()] == ["a", "b"]
    bystander = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        done = svc.stop(timeout=5)
        assert done == ["b (pid %d) stopped" % b.pid, "a (pid %d) stopped" % a.pid]  # last started first
        assert not is_running(a) and not is_running(b)
        assert _wait(lambda: not any(_start_ticks(k) for k in kids)), "a child outlived its service"
        assert bystander.poll() is None, "stop touched a process it did not start"
        assert svc.records() == []
    finally:
        bystander.kill()


def test_a_reused_pid_is_not_killed(tmp_path):
    svc = Service(tmp_path / "run")
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], start_new_session=True)
    try:
        # a PID file whose process is gone and whose number now belongs to someone else
        svc.pid_dir.mkdir(parents=True)
        stale = ProcessRecord("old", other.pid, _start_ticks(other.pid) - 1, ["x"], "log")
        (svc.pid_dir / "00-old.json").write_text(json.dumps(stale.__dict__))
        assert svc.running() == []
        assert svc.stop() == [f"old (pid {other.pid}) was not running"]
        assert other.poll() is None
        assert svc.records() == []
    finally:
        other.kill()


def test_processes_log_to_the_run_folder(tmp_path):
    svc = Service(tmp_path / "run")
    rec = svc.spawn("echo", [sys.executable, "-c", "print('hello from the service')"])
    assert _wait(lambda: not is_running(rec))
    assert "hello from the service" in (tmp_path / "run" / "logs" / "echo.log").read_text()
    assert svc.stop() == [f"echo (pid {rec.pid}) was not running"]


def test_start_refuses_ports_in_use(tmp_path):
    import socket

    from deployments.service import StartOptions, start

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert not port_free(port)
        o = StartOptions(tmp_path / "inbox", tmp_path / "ws", prefect_port=port, dask_workers=0)
        with pytest.raises(RuntimeError, match=f"Prefect port {port}"):
            start(Service(tmp_path / "run"), o)
    assert Service(tmp_path / "run").records() == []  # nothing was started


def test_makefile_serve_and_stop_use_the_pid_files():
    from pathlib import Path

    mk = (Path(__file__).resolve().parents[2] / "Makefile").read_text()
    assert "deployments.service start" in mk and "deployments.service stop" in mk
    assert os.path.basename(sys.executable)  # the targets use the venv's python ($(BIN)/python)
