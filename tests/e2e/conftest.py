"""One lab per test session: a real Prefect server, MLflow server, Dask
scheduler with two `dask worker` processes, and the served deployments
(`python -m deployments.serve`) watching an inbox, all on 127.0.0.1.

The servers start in parallel (about 30 s on two cores) and are shared by
tests/e2e/test_services.py, test_faults.py and test_screenshots.py. Every
process is started by pid (tests/services.py) and stopped at the end: right
after the last e2e test (`pytest_runtest_teardown` below), so the rest of the
suite does not pay for idle servers and a watcher polling every few seconds.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from services import (Service, _spawn, free_port, prefect_env, start_dask_scheduler, start_dask_worker,
                      start_mlflow_server, start_prefect_server, stop_all, wait_workers)

E2E_DIR = Path(__file__).resolve().parent
REPO = E2E_DIR.parent.parent
WATCH_INTERVAL_S = 15.0
"""Inbox scan interval of the served watcher in tests (60 s in production)."""
SETTLE_S = 1.0

SERVER_ENV = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    # MLflow 3 otherwise starts eight job-runner processes (GenAI jobs) per server.
    "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
}


SIM = {"seed": 7}
"""Overrides of the simulator's "tiny" preset for the session every e2e
session is a relabelled copy of (two sequences of ~16 frames, ~25 MB: fewer
leave no room for the markers' switch-on and -off events)."""


def simulated_base(cache_root: Path) -> Path:
    """The simulated session, generated once and kept in `cache_root` under a
    key of the simulator config and source (a change of either regenerates it)."""
    from egopressure.codeversion import source_hash
    from egopressure.configbase import canonical_json, content_hash
    from egopressure.synth import sim_preset, simulate_session

    cfg = sim_preset("tiny", **SIM)
    key = content_hash(canonical_json({"cfg": cfg.model_dump(mode="json"), "code": source_hash("egopressure.synth"),
                                       "raw": source_hash("egopressure.io.raw")}))[:16]
    final = cache_root / f"sim-{key}"
    if (final / "COMPLETE").is_file():
        return final
    for old in cache_root.glob("sim-*"):  # sessions of an older simulator or config
        shutil.rmtree(old, ignore_errors=True)
    tmp = cache_root / f".sim-{key}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(Path(str(tmp) + ".groundtruth"), ignore_errors=True)
    simulate_session(tmp, cfg)
    shutil.rmtree(Path(str(tmp) + ".groundtruth"), ignore_errors=True)  # not needed by these tests
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return final


def relabel_session(base: Path, dst: Path, participant: int, session_id: str) -> Path:
    """Copy `base` (participant p_001) to `dst` as participant
    `p_<participant>` with session id `session_id`: sequence folders renamed,
    session.json and sequence.json rewritten; every other file is a hard link
    (never modify one in place: unlink and rewrite it). COMPLETE comes last,
    as a rig writes it."""
    new = f"p_{participant:03d}"
    tmp_complete = None
    for src in sorted(base.rglob("*")):
        rel = src.relative_to(base).as_posix().replace("p_001_", f"{new}_")
        out = dst / rel
        if src.is_dir():
            out.mkdir(parents=True, exist_ok=True)
            continue
        out.parent.mkdir(parents=True, exist_ok=True)
        if src.name == "COMPLETE":
            tmp_complete = (src, out)
        elif src.name in ("session.json", "sequence.json"):
            d = json.loads(src.read_text())
            if src.name == "session.json":
                d["session"] = session_id
                d["sequences"] = [n.replace("p_001_", f"{new}_", 1) for n in d["sequences"]]
            else:
                d["participant"]["id"] = new
                d["participant"]["sequence_name"] = d["participant"].get("sequence_name", "").replace(
                    "p_001_", f"{new}_", 1)
            out.write_text(json.dumps(d, indent=2))
        else:
            os.link(src, out)
    src, out = tmp_complete
    shutil.copyfile(src, out)
    return dst


@dataclass
class Lab:
    """The running services and the served deployments' inbox and workspace."""

    root: Path
    prefect: Service
    mlflow: Service
    scheduler: Service
    workers: dict[str, Service]
    inbox: Path
    workspace: Path
    env: dict[str, str]
    """What a client needs: PREFECT_API_URL, MLFLOW_TRACKING_URI, ..."""
    cache: Path = REPO / "out" / "e2e-cache"
    base: Path | BaseException | None = None
    """The simulated session (see `simulated_base`)."""
    runner: Service | None = None
    config_path: Path | None = None
    closed: bool = False
    saved_env: dict = field(default_factory=dict)
    """The environment before the lab set its servers' addresses; restored by close()."""
    facts: dict = field(default_factory=dict)
    """Results later tests reuse (ids of the integration run's flow runs)."""

    # -- sessions

    def sequences(self, participant: int) -> list[str]:
        """The sequence names of participant `p_<participant>`'s sessions."""
        names = json.loads((self.base_session() / "session.json").read_text())["sequences"]
        return [n.replace("p_001_", f"p_{participant:03d}_", 1) for n in names]

    def session(self, folder: str, participant: int, into: Path | None = None, session_id: str | None = None) -> Path:
        """Deliver a simulated session of participant `participant` (session id
        `session_id`, default `lab-<participant>`) into the inbox (or `into`):
        files first, COMPLETE last, as the rig's writer does."""
        return relabel_session(self.base_session(), (into or self.inbox) / folder, participant,
                               session_id or f"lab-{participant}")

    def base_session(self) -> Path:
        if isinstance(self.base, BaseException):
            raise self.base
        if self.base is None:
            self.base = simulated_base(self.cache)
        return self.base

    # -- Prefect queries

    def session_runs(self, session_id: str, flow: str = "process-session") -> list:
        from deployments import prefect_api as api

        return api.flow_runs(tags=[f"session:{session_id}"], flow_name=flow)

    def wait_session_runs(self, session_id: str, n: int = 1, timeout: float = 240, terminal: bool = True) -> list:
        """Wait until `n` process-session runs of `session_id` exist (and are
        finished, if `terminal`); fail with the runner's log tail otherwise."""
        from deployments import prefect_api as api

        deadline = time.monotonic() + timeout
        runs: list = []
        while time.monotonic() < deadline:
            runs = self.session_runs(session_id)
            if len(runs) >= n and (not terminal or all(r.state and r.state.type.value in api.TERMINAL
                                                       for r in runs)):
                return runs
            time.sleep(1.0)
        raise AssertionError(f"session {session_id}: {len(runs)} run(s) "
                             f"{[(r.name, r.state.name if r.state else None) for r in runs]} after {timeout:.0f} s; "
                             f"runner log:\n{self.runner.tail(60) if self.runner else ''}")

    # -- faults

    def restart_prefect(self, down_s: float = 0.0) -> None:
        """Stop the Prefect server (SIGTERM to its group), stay down `down_s`,
        start it again on the same port and database."""
        port = int(self.prefect.url.rsplit(":", 1)[1])
        self.prefect.stop()
        time.sleep(down_s)
        api_url = os.environ.pop("PREFECT_API_URL")  # the server must not inherit a client setting
        try:
            self.prefect = start_prefect_server(Path(self.prefect.env["PREFECT_HOME"]), port=port, timeout=240)
        finally:
            os.environ["PREFECT_API_URL"] = api_url

    def add_worker(self, name: str) -> Service:
        w = start_dask_worker(self.root, self.scheduler.url, name, self.env)
        self.workers[name] = w
        wait_workers(self.scheduler.url, len([x for x in self.workers.values() if x.alive()]))
        warm_workers(self.scheduler.url)
        return w

    # -- lifecycle

    def start_runner(self) -> Service:
        """`python -m deployments.serve` for the inbox and workspace; returns
        once the four deployments are registered."""
        from deployments import prefect_api as api
        from deployments.names import (BACKFILL_DEPLOYMENT, PROCESS_DEPLOYMENT, RERUN_DEPLOYMENT,
                                       WATCHER_DEPLOYMENT)

        log = self.root / "serve.log"
        cmd = [sys.executable, "-m", "deployments.serve", "--inbox", str(self.inbox), "--workspace",
               str(self.workspace), "--config", str(self.config_path), "--interval", str(WATCH_INTERVAL_S),
               "--settle", str(SETTLE_S), "--limit", "6"]
        env = {**self.env, "PREFECT_RUNNER_POLL_FREQUENCY": "2", "PREFECT_LOGGING_LEVEL": "INFO"}
        proc = _spawn("serve", cmd, log, env)
        self.runner = Service("deployments runner", proc, "", log, env)
        deadline = time.monotonic() + 180
        names = [WATCHER_DEPLOYMENT, PROCESS_DEPLOYMENT, RERUN_DEPLOYMENT, BACKFILL_DEPLOYMENT]
        while time.monotonic() < deadline:
            if not self.runner.alive():
                raise RuntimeError(f"deployments runner exited:\n{self.runner.tail()}")
            try:
                if all(api.deployment_exists(n) for n in names) and "being served" in log.read_text(errors="replace"):
                    return self.runner
            except Exception:
                pass
            time.sleep(1.0)
        raise TimeoutError(f"deployments not served after 180 s:\n{self.runner.tail()}")

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        stop_all([self.runner, *self.workers.values(), self.scheduler, self.mlflow, self.prefect])
        for k, v in self.saved_env.items():  # nothing after the lab may talk to its stopped servers
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def warm_workers(scheduler: str) -> None:
    """What `--preload deployments.preload` does for `make serve`'s workers:
    import the stage tasks, MLflow and every stage module once, so the first
    task of a test does not pay for them."""
    from distributed import Client

    with Client(scheduler, timeout=60) as c:
        c.run(lambda: __import__("deployments.preload") and None)


def _start_all(root: Path, cache: Path) -> dict:
    """In parallel threads: the Prefect server, the MLflow server, the Dask
    scheduler with two warmed-up workers, and the simulated session. The
    ports are chosen first, so the workers know the API URL before the
    servers answer."""
    prefect_port, mlflow_port = free_port(), free_port()
    client_env = {**SERVER_ENV, **prefect_env(root / "prefect", prefect_port),
                  "MLFLOW_TRACKING_URI": f"http://127.0.0.1:{mlflow_port}",
                  # a flow run outlives a server restart of up to ~4 min (backoff 2, 4, ... 128 s), as in
                  # docs/operations.md's lab settings
                  "PREFECT_CLIENT_MAX_RETRIES": "7"}
    out: dict[str, object] = {"env": client_env}

    def dask():
        scheduler = start_dask_scheduler(root)
        out["scheduler"] = scheduler
        workers = {f"w{i}": start_dask_worker(root, scheduler.url, f"w{i}", client_env) for i in range(2)}
        out["workers"] = workers
        wait_workers(scheduler.url, 2)
        warm_workers(scheduler.url)
        return workers

    def run(name, fn):
        t0 = time.monotonic()
        try:
            out[name] = fn()
        except BaseException as exc:  # re-raised below, after every thread ended
            out[name] = exc
        out[f"{name}_s"] = time.monotonic() - t0

    jobs = {"prefect": lambda: start_prefect_server(root / "prefect", port=prefect_port, timeout=240),
            "mlflow": lambda: start_mlflow_server(root / "mlflow", port=mlflow_port, timeout=240),
            "dask": dask,
            "sim": lambda: simulated_base(cache)}
    threads = [threading.Thread(target=run, args=item) for item in jobs.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    errors = [out[k] for k in ("prefect", "mlflow", "dask") if isinstance(out[k], BaseException)]
    if errors:
        services = [out.get(k) for k in ("prefect", "mlflow", "scheduler")] + list((out.get("workers") or {}).values())
        for v in services:
            if isinstance(v, Service):
                v.stop()
        raise errors[0]
    return out


_LAB: Lab | None = None


@pytest.fixture(scope="session")
def lab(tmp_path_factory) -> Lab:
    """The running services, with the deployments served (see module docstring)."""
    global _LAB
    from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings

    root = tmp_path_factory.mktemp("lab")
    saved = {k: os.environ.get(k) for k in [*SERVER_ENV, "PREFECT_API_URL", "MLFLOW_TRACKING_URI", "PREFECT_HOME",
                                           "PREFECT_UI_API_URL", "PREFECT_SERVER_API_HOST",
                                           "PREFECT_SERVER_API_PORT"]}
    os.environ.update(SERVER_ENV)
    cache = Path(os.environ.get("EGOPRESSURE_TEST_CACHE", REPO / "out" / "e2e-cache"))
    cache.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    up = _start_all(root, cache)
    timings = {f"{k}_s": up[f"{k}_s"] for k in ("prefect", "mlflow", "dask", "sim")}
    env = up["env"]
    lab = Lab(root, up["prefect"], up["mlflow"], up["scheduler"], up["workers"], root / "inbox", root / "workspace",
              env, cache=cache, base=up["sim"])
    lab.saved_env = saved
    _LAB = lab
    try:
        os.environ.update(env)  # this process, and what it starts, talk to these servers
        with temporary_settings({PREFECT_API_URL: env["PREFECT_API_URL"], PREFECT_HOME: env["PREFECT_HOME"]}):
            lab.inbox.mkdir()
            lab.config_path = root / "lab.yaml"
            # the quick preset's budget for the fitting stages (configs/presets/quick.yaml), one ingest worker
            lab.config_path.write_text((REPO / "configs" / "presets" / "quick.yaml").read_text()
                                       + f"runtime:\n  dask_address: {lab.scheduler.url}\n  torch_threads: 1\n"
                                       "ingest:\n  workers: 1\n")
            t1 = time.monotonic()
            lab.start_runner()
            timings["runner_s"] = time.monotonic() - t1
            timings["total_s"] = time.monotonic() - t0
            lab.facts["startup"] = timings
            print(f"\nlab up: {', '.join(f'{k} {v:.0f}' for k, v in timings.items())}", flush=True)
            yield lab
    finally:
        lab.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


MODULE_ORDER = ["test_services.py", "test_screenshots.py", "test_caching.py", "test_faults.py"]
"""The integration run first, its screenshots next, the cache across flow runs, the faults last."""


def pytest_collection_modifyitems(session, config, items):
    """Order the e2e modules as MODULE_ORDER says, in the slots they hold."""
    slots = [i for i, it in enumerate(items) if E2E_DIR in Path(str(it.fspath)).parents]
    rank = {name: k for k, name in enumerate(MODULE_ORDER)}
    ordered = sorted((items[i] for i in slots), key=lambda it: rank.get(Path(str(it.fspath)).name, len(rank)))
    for i, it in zip(slots, ordered):
        items[i] = it


def pytest_runtest_teardown(item, nextitem):
    """Stop the lab as soon as the last test of tests/e2e that may use it ran."""
    if _LAB is not None and (nextitem is None or E2E_DIR not in Path(str(nextitem.fspath)).parents):
        _LAB.close()


INTEGRATION_SESSIONS = {"lab-101": 101, "lab-102": 102}


@pytest.fixture(scope="session")
def integration(lab):
    """Drop two sessions into the running service's inbox and wait until both
    are processed (the integration run of test_services.py, whose flow runs
    test_screenshots.py photographs). Returns {session id: flow run}."""
    t0 = time.time()
    for sid, p in INTEGRATION_SESSIONS.items():
        lab.session(f"s{p}", p)
    runs = {sid: lab.wait_session_runs(sid, timeout=300) for sid in INTEGRATION_SESSIONS}
    lab.facts["integration_s"] = time.time() - t0
    # the undisturbed outputs of lab-102, before later tests re-run it with other configs
    seqs = {f"lab-102/{n}" for n in lab.sequences(INTEGRATION_SESSIONS["lab-102"])}  # ids <session>/<sequence>
    lab.facts["lab-102 outputs"] = {k: v for k, v in fingerprint_store(lab.workspace).items() if k[0] in seqs}
    return {sid: r[0] for sid, r in runs.items()}


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    """Where e2e tests keep what a person should look at (screenshots): out/e2e/
    in the repository (git-ignored), or $EGOPRESSURE_E2E_OUT."""
    d = Path(os.environ.get("EGOPRESSURE_E2E_OUT", REPO / "out" / "e2e"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def fingerprint_store(workspace: Path) -> dict:
    """Per (sequence, stage): the stage key and a digest of every dataset's
    values and every attribute except provenance (write id, time, pid) and
    the summary metrics (they include wall-clock rates such as ingest's
    mb_per_s): two workspaces with equal fingerprints hold identical outputs."""
    import hashlib

    import h5py
    import numpy as np

    from egopressure.io.store import Workspace

    # manifest_json: the export's digests of release files, which carry the session's own id and paths
    # (the release's content is checked by tests/io/test_release.py)
    # inputs_json: the raw sequence's path (where this copy of the session lies) beside its content key
    skip = {"write_id", "created_utc", "computed_by", "metrics_json", "manifest_json", "inputs_json"}
    ws = Workspace(workspace)
    root = str(Path(workspace).resolve())
    out = {}
    for seq in ws.sequences():
        store = ws.sequence(seq)
        for stage in store.stages():
            h = hashlib.blake2b(digest_size=16)
            with h5py.File(store.stage_path(stage), "r") as f:
                def visit(name, obj):
                    h.update(name.encode())
                    for k in sorted(obj.attrs):
                        if k not in skip:
                            # the workspace's own path (the export's release root) is not content
                            text = repr(np.asarray(obj.attrs[k]).tolist()).replace(root, "<workspace>")
                            h.update(k.encode() + text.encode())
                    if isinstance(obj, h5py.Dataset):
                        data = obj[()]
                        if obj.dtype.kind == "O":
                            for item in data:
                                h.update(np.asarray(item).tobytes())
                        else:
                            h.update(np.ascontiguousarray(data).tobytes())
                for k in sorted(f.attrs):
                    if k not in skip:
                        h.update(k.encode() + repr(np.asarray(f.attrs[k]).tolist()).encode())
                f.visititems(visit)
            out[(seq, stage)] = (store.info(stage).key, h.hexdigest())
    return out




@pytest.fixture(scope="session")
def store_fingerprint():
    """`fingerprint_store` (test modules cannot import conftest)."""
    return fingerprint_store
