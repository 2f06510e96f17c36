"""Start and stop the real services tests need (Prefect server, MLflow server,
Dask scheduler and workers) on 127.0.0.1, each by process id.

Every service runs in its own process group and is stopped by killing that
group, so nothing it spawned outlives the test session.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from dataclasses import dataclass, field
from pathlib import Path

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Service:
    name: str
    proc: subprocess.Popen
    url: str
    log: Path
    env: dict = field(default_factory=dict)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 20.0) -> None:
        if self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def terminate(self) -> None:
        """SIGTERM to the process group, without waiting (see `stop_all`)."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    def kill(self) -> None:
        """Hard kill (fault tests)."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


def stop_all(services, timeout: float = 20.0) -> None:
    """Stop several services at once: SIGTERM to every group first, then wait
    (one by one they took 34 s at the end of the e2e tests)."""
    services = [s for s in services if s is not None]
    for svc in services:
        svc.terminate()
    for svc in services:
        svc.stop(timeout)  # waits; SIGKILL if it outlives the timeout


def _spawn(name: str, cmd: list[str], log: Path, env: dict) -> subprocess.Popen:
    log.parent.mkdir(parents=True, exist_ok=True)
    f = open(log, "ab")
    return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env={**os.environ, **env},
                            start_new_session=True)


def wait_http(url: str, svc: Service, timeout: float) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if not svc.alive():
            raise RuntimeError(f"{svc.name} exited during start-up:\n{svc.tail()}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.5)
    svc.stop()
    raise TimeoutError(f"{svc.name} not healthy at {url} after {timeout:.0f} s:\n{svc.tail()}")


def prefect_env(home: Path, port: int) -> dict:
    return {
        "PREFECT_HOME": str(home),
        "PREFECT_API_URL": f"http://127.0.0.1:{port}/api",
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        "PREFECT_SERVER_API_HOST": "127.0.0.1",
        "PREFECT_SERVER_API_PORT": str(port),
        "PREFECT_UI_API_URL": f"http://127.0.0.1:{port}/api",
        "PREFECT_UI_URL": f"http://127.0.0.1:{port}",  # the server renders run links (automations) from it
    }


def start_prefect_server(home: Path, port: int | None = None, timeout: float = 120) -> Service:
    port = port or free_port()
    env = prefect_env(home, port)
    env.pop("PREFECT_API_URL")  # the server itself must not look for another API
    proc = _spawn("prefect", [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
                  home / "prefect-server.log", env)
    svc = Service("prefect server", proc, f"http://127.0.0.1:{port}", home / "prefect-server.log",
                  prefect_env(home, port))
    wait_http(f"{svc.url}/api/health", svc, timeout)
    return svc


def start_mlflow_server(root: Path, port: int | None = None, timeout: float = 120) -> Service:
    port = port or free_port()
    root.mkdir(parents=True, exist_ok=True)
    cmd = [str(BIN / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{root / 'mlflow.db'}",
           "--artifacts-destination", str(root / "artifacts"), "--host", "127.0.0.1", "--port", str(port),
           "--workers", "1"]
    proc = _spawn("mlflow", cmd, root / "mlflow-server.log", {})
    svc = Service("mlflow server", proc, f"http://127.0.0.1:{port}", root / "mlflow-server.log",
                  {"MLFLOW_TRACKING_URI": f"http://127.0.0.1:{port}"})
    wait_http(f"{svc.url}/health", svc, timeout)
    return svc


def start_dask_scheduler(root: Path, port: int | None = None, timeout: float = 60) -> Service:
    port = port or free_port()
    cmd = [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
           "--dashboard-address", f"127.0.0.1:{free_port()}"]
    proc = _spawn("dask-scheduler", cmd, root / "dask-scheduler.log", {})
    svc = Service("dask scheduler", proc, f"tcp://127.0.0.1:{port}", root / "dask-scheduler.log")
    deadline = time.time() + timeout
    while time.time() < deadline:
        if not svc.alive():
            raise RuntimeError(f"dask scheduler exited:\n{svc.tail()}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return svc
        time.sleep(0.3)
    svc.stop()
    raise TimeoutError(f"dask scheduler not up on {port}:\n{svc.tail()}")


def start_dask_worker(root: Path, scheduler: str, name: str, env: dict, nthreads: int = 1,
                      memory: str = "3GiB") -> Service:
    cmd = [str(BIN / "dask"), "worker", scheduler, "--nworkers", "1", "--nthreads", str(nthreads),
           "--memory-limit", memory, "--name", name, "--no-dashboard", "--host", "127.0.0.1"]
    log = root / f"dask-worker-{name}.log"
    proc = _spawn("dask-worker", cmd, log, env)
    return Service(f"dask worker {name}", proc, scheduler, log, env)


def wait_workers(scheduler: str, n: int, timeout: float = 60) -> None:
    from distributed import Client

    with Client(scheduler, timeout=timeout) as c:
        c.wait_for_workers(n, timeout=timeout)


class WebhookReceiver:
    """An HTTP server on 127.0.0.1 (a thread of the test process) that records
    every request body, standing in for a lab's notification webhook. Use as a
    context manager, or call `stop()`."""

    def __init__(self, port: int = 0):
        self.requests: list[dict] = []
        """One entry per request: `method`, `path`, `body` (str), `json` (parsed, or None)."""
        self._cond = threading.Condition()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def _record(self) -> None:
                raw = self.rfile.read(int(self.headers.get("Content-Length") or 0)).decode(errors="replace")
                try:
                    parsed = json.loads(raw) if raw else None
                except ValueError:
                    parsed = None
                with receiver._cond:
                    receiver.requests.append({"method": self.command, "path": self.path, "body": raw,
                                              "json": parsed})
                    receiver._cond.notify_all()
                self.send_response(200)
                self.send_header("Content-Length", "0")
                self.end_headers()

            do_POST = do_PUT = do_PATCH = do_GET = _record

            def log_message(self, *args) -> None:  # keep pytest's output clean
                pass

        self._server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.url = f"http://127.0.0.1:{self._server.server_address[1]}/hook"
        self._thread = threading.Thread(target=self._server.serve_forever, name="webhook-receiver", daemon=True)
        self._thread.start()

    def wait_for(self, predicate, timeout: float) -> dict | None:
        """The first recorded request for which `predicate(request)` is true,
        waiting up to `timeout` seconds for it (None: none came)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for req in self.requests:
                    if predicate(req):
                        return req
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(10)

    def __enter__(self) -> "WebhookReceiver":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def refuses(address: str, security) -> bool:
    """True when a client with `security` cannot open a connection to `address`
    (one attempt of at most 3 s, on a private event loop: no Client loop thread)."""
    import asyncio

    from distributed.comm import connect

    async def attempt() -> None:
        comm = await connect(address, timeout="3s", **security.get_connection_args("client"))
        await comm.close()

    try:
        asyncio.run(attempt())
    except (OSError, TypeError):  # TypeError: no TLS context at all
        return True
    return False
