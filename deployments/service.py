"""`make serve` / `make stop`: the local service on one machine.

`start` launches, each in its own process group and bound to 127.0.0.1:

```
prefect server   http://127.0.0.1:4200       UI + API (/api), DB in <workspace>/services/prefect
mlflow server    http://127.0.0.1:5000       sqlite DB + artifact store in <workspace>/services/mlflow
dask scheduler   tcp://127.0.0.1:8786        dashboard http://127.0.0.1:8787/status   (--dask-workers 0: none)
dask worker      --nworkers N --nthreads 1   --preload deployments.preload (flows use it via runtime.dask_address)
deployments      python -m deployments.serve  inbox watcher, process-session, rerun-session, backfill
```

Failure handling is Prefect's own (deployments/automations.py): the
deployments process runs every flow run with heartbeats
(`PREFECT_FLOWS_HEARTBEAT_FREQUENCY`), and once the server is healthy
`python -m deployments.automations apply` creates or updates, idempotently, the
zombie automation (a Running run without heartbeats is set to Crashed) and,
with `--webhook-url` / `EGOPRESSURE_WEBHOOK_URL`, the notification of flow
runs that fail or crash. The server gets `PREFECT_UI_URL` for the run links
in those notifications.

waits until each is healthy, records one PID file per process under the run
folder (`.run/` by default: pid, the kernel's start time of that pid, the
command, the log file), and prints the dashboard URLs. `stop` stops exactly
those processes: a PID whose start time no longer matches (the process ended
and the number was reused) is left alone. Logs go to `<run dir>/logs/`.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path

from deployments import automations

BIN = Path(sys.executable).parent
HOST = "127.0.0.1"
MLFLOW_SERVER_ENV = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
"""MLflow 3's server otherwise starts a job runner with eight huey consumer
processes (GenAI trace jobs, unused here): 2 processes instead of 11, ready in
~18 s instead of ~30 s, and it stops on SIGTERM in seconds."""


@dataclass
class ProcessRecord:
    """One started process, as its PID file records it."""

    name: str
    pid: int
    start_ticks: int
    """Field 22 of /proc/<pid>/stat: tells this process from a later one with the same pid."""
    cmd: list[str]
    log: str
    url: str = ""


def _start_ticks(pid: int) -> int | None:
    """The kernel's start time of process `pid` (None: no such live process;
    a zombie, ended but not yet reaped, counts as ended)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after "(comm)": state is field 3, starttime field 22
    if fields[0] in ("Z", "X"):
        return None
    return int(fields[19])


def is_running(rec: ProcessRecord) -> bool:
    """True if the recorded process (not merely its pid number) still runs."""
    return _start_ticks(rec.pid) == rec.start_ticks


def port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        return s.connect_ex((HOST, port)) != 0


class Service:
    """The processes of one `make serve`, tracked by PID files in `run_dir`."""

    def __init__(self, run_dir: str | os.PathLike = ".run"):
        self.run_dir = Path(run_dir).resolve()
        self.pid_dir = self.run_dir / "pids"
        self.log_dir = self.run_dir / "logs"

    # -- records

    def records(self) -> list[ProcessRecord]:
        """PID files in start order."""
        if not self.pid_dir.is_dir():
            return []
        recs = [ProcessRecord(**json.loads(p.read_text())) for p in sorted(self.pid_dir.glob("*.json"))]
        return recs

    def running(self) -> list[ProcessRecord]:
        return [r for r in self.records() if is_running(r)]

    # -- start

    def spawn(self, name: str, cmd: list[str], env: dict[str, str] | None = None, url: str = "") -> ProcessRecord:
        """Start `cmd` in its own session (process group) and write its PID file."""
        self.pid_dir.mkdir(parents=True, exist_ok=True)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = self.log_dir / f"{name}.log"
        with open(log, "ab") as f:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    env={**os.environ, **(env or {})}, start_new_session=True)
        ticks = None
        for _ in range(50):
            ticks = _start_ticks(proc.pid)
            if ticks is not None:
                break
            time.sleep(0.02)
        rec = ProcessRecord(name, proc.pid, int(ticks or 0), cmd, str(log), url)
        n = len(list(self.pid_dir.glob("*.json")))
        (self.pid_dir / f"{n:02d}-{name}.json").write_text(json.dumps(asdict(rec), indent=1))
        return rec

    def wait_healthy(self, rec: ProcessRecord, check, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not is_running(rec):
                raise RuntimeError(f"{rec.name} exited during start-up; log {rec.log}:\n{_tail(rec.log)}")
            if check():
                return
            time.sleep(0.5)
        raise TimeoutError(f"{rec.name} not healthy after {timeout:.0f} s; log {rec.log}:\n{_tail(rec.log)}")

    # -- stop

    def stop(self, timeout: float = 20.0) -> list[str]:
        """Stop every recorded process (last started first): SIGTERM to its
        process group, SIGKILL after `timeout`. Returns what was done."""
        done = []
        for path in sorted(self.pid_dir.glob("*.json"), reverse=True) if self.pid_dir.is_dir() else []:
            rec = ProcessRecord(**json.loads(path.read_text()))
            if not is_running(rec):
                done.append(f"{rec.name} (pid {rec.pid}) was not running")
                path.unlink()
                continue
            _signal_group(rec.pid, signal.SIGTERM)
            deadline = time.monotonic() + timeout
            while is_running(rec) and time.monotonic() < deadline:
                time.sleep(0.2)
            if is_running(rec):
                _signal_group(rec.pid, signal.SIGKILL)
                done.append(f"{rec.name} (pid {rec.pid}) killed")
            else:
                done.append(f"{rec.name} (pid {rec.pid}) stopped")
            path.unlink()
        return done


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)  # the group of a start_new_session child has its pid as id
    except ProcessLookupError:
        pass


def _tail(path: str, n: int = 30) -> str:
    try:
        return "\n".join(Path(path).read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def _http_ok(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


def _tcp_open(port: int) -> bool:
    return not port_free(port)


@dataclass
class StartOptions:
    inbox: Path
    workspace: Path
    config: Path | None = None
    overrides: tuple[str, ...] = ()
    prefect_port: int = 4200
    mlflow_port: int = 5000
    dask_port: int = 8786
    dask_dashboard_port: int = 8787
    dask_workers: int = 2
    interval_s: float = 60.0
    settle_s: float = 10.0
    limit: int = 4
    webhook_url: str | None = None
    """Where Prefect sends a notification for every flow run that fails or crashes (None: no notifications)."""
    max_runs: int = 2
    """process-session runs at once (the deployment's concurrency limit; further runs wait, ENQUEUE)."""


def automations_command(o: StartOptions) -> list[str]:
    """The command that creates or updates the server's automations (zombie
    detection; the failure notification when `o.webhook_url` is set)."""
    cmd = [sys.executable, "-m", "deployments.automations", "apply"]
    return cmd + ["--webhook-url", o.webhook_url] if o.webhook_url else cmd


def apply_automations(svc: Service, o: StartOptions, client_env: dict[str, str]) -> list[str]:
    """Run `automations_command` against the started server; its output goes
    to `<run dir>/logs/automations.log` and is returned, one line each."""
    svc.log_dir.mkdir(parents=True, exist_ok=True)
    log = svc.log_dir / "automations.log"
    env = {**os.environ, **client_env}
    env.pop(automations.WEBHOOK_ENV, None)  # the option decides, as `o.webhook_url` already read it
    r = subprocess.run(automations_command(o), env=env, capture_output=True, text=True, timeout=180,
                       stdin=subprocess.DEVNULL)
    with open(log, "a") as f:
        f.write(r.stdout + r.stderr)
    if r.returncode != 0:
        raise RuntimeError(f"creating the Prefect automations failed; log {log}:\n{(r.stdout + r.stderr)[-3000:]}")
    return [line for line in r.stdout.splitlines() if line.strip()]


def start(svc: Service, o: StartOptions, report: list[str] | None = None) -> dict[str, str]:
    """Start everything (see the module docstring); on any failure stop what
    was started and raise. Returns the URLs; the automations' lines are
    appended to `report` if given."""
    if svc.running():
        raise RuntimeError(f"already running (PID files in {svc.pid_dir}); `make stop` first")
    svc.stop()  # clear stale PID files
    ports = {"Prefect": o.prefect_port, "MLflow": o.mlflow_port}
    if o.dask_workers:
        ports.update({"Dask scheduler": o.dask_port, "Dask dashboard": o.dask_dashboard_port})
    busy = [f"{k} port {p}" for k, p in ports.items() if not port_free(p)]
    if busy:
        raise RuntimeError(f"in use on {HOST}: {', '.join(busy)} (another service? choose other ports)")
    ws = o.workspace.resolve()
    data = ws / "services"
    (data / "prefect").mkdir(parents=True, exist_ok=True)
    (data / "mlflow").mkdir(parents=True, exist_ok=True)
    o.inbox.mkdir(parents=True, exist_ok=True)
    api = f"http://{HOST}:{o.prefect_port}/api"
    env = {"PREFECT_HOME": str(data / "prefect"), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "PREFECT_SERVER_API_HOST": HOST, "PREFECT_SERVER_API_PORT": str(o.prefect_port),
           "PREFECT_UI_API_URL": api, "PREFECT_UI_URL": f"http://{HOST}:{o.prefect_port}",
           "PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED": "true",  # triggers + actions: the automations run there
           # concurrency-slot leases on disk (PREFECT_HOME): a server restart keeps them, a dead run's lease expires
           "PREFECT_SERVER_CONCURRENCY_LEASE_STORAGE": "prefect.server.concurrency.lease_storage.filesystem",
           "PREFECT_SERVER_DEPLOYMENTS_CONCURRENCY_SLOT_WAIT_SECONDS": "10"}  # a queued run starts <= 10 s after
    client_env = {**env, "PREFECT_API_URL": api, "MLFLOW_TRACKING_URI": f"http://{HOST}:{o.mlflow_port}"}
    urls = {"Prefect UI": f"http://{HOST}:{o.prefect_port}", "MLflow UI": f"http://{HOST}:{o.mlflow_port}"}
    try:
        prefect = svc.spawn("prefect-server", [str(BIN / "prefect"), "server", "start", "--host", HOST, "--port",
                                               str(o.prefect_port)], env, urls["Prefect UI"])
        mlflow = svc.spawn("mlflow-server", [
            str(BIN / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{data / 'mlflow' / 'mlflow.db'}",
            "--artifacts-destination", str(data / "mlflow" / "artifacts"), "--host", HOST,
            "--port", str(o.mlflow_port), "--workers", "1"], MLFLOW_SERVER_ENV, urls["MLflow UI"])
        overrides = list(o.overrides)
        if o.dask_workers:
            from flows.runtime import DASK_WORKER_ENV

            sched = f"tcp://{HOST}:{o.dask_port}"
            svc.spawn("dask-scheduler", [str(BIN / "dask"), "scheduler", "--host", HOST, "--port", str(o.dask_port),
                                         "--dashboard-address", f"{HOST}:{o.dask_dashboard_port}"], {}, sched)
            urls["Dask dashboard"] = f"http://{HOST}:{o.dask_dashboard_port}/status"
            svc.wait_healthy(svc.records()[-1], lambda: _tcp_open(o.dask_port), 60)
            svc.spawn("dask-workers", [str(BIN / "dask"), "worker", sched, "--nworkers", str(o.dask_workers),
                                       "--nthreads", "1", "--host", HOST, "--no-dashboard",
                                       "--preload", "deployments.preload"],
                      {**client_env, **DASK_WORKER_ENV})  # imports paid once, at start
            overrides.append(f"runtime.dask_address={sched}")
        svc.wait_healthy(prefect, lambda: _http_ok(f"{api}/health"), 180)
        svc.wait_healthy(mlflow, lambda: _http_ok(f"{urls['MLflow UI']}/health"), 180)
        lines = apply_automations(svc, o, client_env)  # before any flow run can start
        if report is not None:
            report.extend(lines)
        cmd = [sys.executable, "-m", "deployments.serve", "--inbox", str(o.inbox.resolve()), "--workspace", str(ws),
               "--interval", str(o.interval_s), "--settle", str(o.settle_s), "--limit", str(o.limit),
               "--max-runs", str(o.max_runs)]
        if o.config:
            cmd += ["--config", str(o.config.resolve())]
        for item in overrides:
            cmd += ["--set", item]
        t_runner = time.time()
        runner = svc.spawn("deployments", cmd, {**client_env, **automations.heartbeat_env()})
        svc.wait_healthy(runner, lambda: _deployments_registered(api, t_runner), 180)
    except BaseException:
        svc.stop()
        raise
    return urls


def _deployments_registered(api: str, since: float) -> bool:
    """True once the runner has (re-)registered all four deployments."""
    import datetime as _dt

    try:
        req = urllib.request.Request(f"{api}/deployments/filter", data=b"{}", method="POST",
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=3) as r:
            deps = json.loads(r.read())
        fresh = [d for d in deps if d["name"] == "egopressure"
                 and _dt.datetime.fromisoformat(d["updated"].replace("Z", "+00:00")).timestamp() >= since - 1]
        return len(fresh) >= 4
    except (OSError, ValueError, KeyError):
        return False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.service", description="make serve / make stop")
    p.add_argument("--run-dir", default=os.environ.get("EGOPRESSURE_RUN_DIR", ".run"))
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("start")
    s.add_argument("--inbox", type=Path, required=True)
    s.add_argument("--workspace", type=Path, required=True)
    s.add_argument("--config", type=Path)
    s.add_argument("--set", dest="overrides", action="append", default=[])
    s.add_argument("--prefect-port", type=int, default=4200)
    s.add_argument("--mlflow-port", type=int, default=5000)
    s.add_argument("--dask-port", type=int, default=8786)
    s.add_argument("--dask-dashboard-port", type=int, default=8787)
    s.add_argument("--dask-workers", type=int, default=2)
    s.add_argument("--interval", type=float, default=60.0)
    s.add_argument("--settle", type=float, default=10.0)
    s.add_argument("--limit", type=int, default=4)
    s.add_argument("--max-runs", type=int, default=2, help="process-session runs at once (further runs queue)")
    s.add_argument("--webhook-url", default=os.environ.get(automations.WEBHOOK_ENV) or None,
                   help=f"notify this URL of failed or crashed flow runs (default ${automations.WEBHOOK_ENV})")
    sub.add_parser("stop")
    sub.add_parser("status")
    a = p.parse_args(argv)
    svc = Service(a.run_dir)
    if a.command == "start":
        o = StartOptions(a.inbox, a.workspace, a.config, tuple(a.overrides), a.prefect_port, a.mlflow_port,
                         a.dask_port, a.dask_dashboard_port, a.dask_workers, a.interval, a.settle, a.limit,
                         a.webhook_url, a.max_runs)
        report: list[str] = []
        try:
            urls = start(svc, o, report)
        except (RuntimeError, TimeoutError) as exc:
            print(f"make serve: {exc}", file=sys.stderr)
            return 1
        print("EgoPressure service running (stop it with `make stop`):")
        for k, v in urls.items():
            print(f"  {k:<15} {v}")
        print(f"  inbox           {o.inbox.resolve()}   (drop complete sessions here)")
        print(f"  logs            {svc.log_dir}")
        for line in report:
            print(f"  {line}")
        print("For the CLI (egopressure status / rerun / backfill):")
        print(f"  export PREFECT_API_URL=http://{HOST}:{o.prefect_port}/api MLFLOW_TRACKING_URI={urls['MLflow UI']}")
        return 0
    if a.command == "stop":
        done = svc.stop()
        print("\n".join(done) if done else f"nothing to stop (no PID files in {svc.pid_dir})")
        return 0
    for r in svc.records():
        print(f"{r.name:<16} pid {r.pid:<8} {'running' if is_running(r) else 'not running'}  {r.url}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
