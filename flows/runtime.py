"""What every flow needs to run: the Dask task runner from the runtime config,
the MLflow tracking URI, and the per-run record of which stages ran.

Placement on a cluster (docs/operations.md, "On a cluster"):

- GPU routing: with `runtime.device: cuda` every fitting stage (a registry
  entry with `device=True`) is submitted inside `dask.annotate(resources=
  {"GPU": 1})` (`submit_stage`), so Dask runs it only on a worker started
  with `--resources GPU=N`; the other stages run anywhere. `cpu` and `auto`
  request nothing (a CPU-only cluster schedules exactly as before; with
  `auto` each task uses the GPU its worker sees, if any). A LocalCluster
  started for `cuda` advertises the label on each worker, one per task slot,
  so the request never limits it.
- TLS: a `tls://` `runtime.dask_address` needs `runtime.dask_tls`, a folder
  with the client's `ca.pem`, `cert.pem` and `key.pem` (`TLS_FILES`), which
  `python -m deployments.slurm` writes for the cluster it starts.
- Torch threads: `runtime.torch_threads` when set; else each task sizes
  torch to the Dask worker it runs on (`tasks.stages._set_torch_threads`),
  and `torch_threads` (host cores / the LocalCluster's task slots) only
  where a task runs outside a Dask worker.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import dask
from prefect_dask import DaskTaskRunner

from egopressure.config import ConfigError, RuntimeConfig
from egopressure.io.store import Workspace

if TYPE_CHECKING:
    from prefect import Task
    from prefect.futures import PrefectFuture

    from egopressure.stages.registry import StageEntry

GPU_RESOURCE = "GPU"
"""The Dask worker resource that marks a GPU (`dask worker --resources GPU=1`)."""

TLS_FILES: dict[str, str] = {"tls_ca_file": "ca.pem", "tls_client_cert": "cert.pem", "tls_client_key": "key.pem"}
"""`distributed.Security` field -> its PEM file in a `runtime.dask_tls` folder."""


def prefect_server_configured() -> bool:
    """True when flows report to a Prefect API server (not the ephemeral one)."""
    from prefect.settings import PREFECT_API_URL

    return bool(PREFECT_API_URL.value())


WORKER_PROFILE_INTERVAL = "100ms"
"""Dask's statistical profiler in the workers samples every thread's stack at
this interval (Dask's default: 10 ms). At 10 ms it cost 8 of 50 CPU seconds of a
single-thread worker running 26 stage tasks (the stacks of Prefect's engine
and torch are deep); at 100 ms the dashboard's profile page keeps working for
a tenth of that. `DASK_WORKER_ENV` carries it to `dask worker` processes."""

DASK_WORKER_ENV = {"DASK_DISTRIBUTED__WORKER__PROFILE__INTERVAL": WORKER_PROFILE_INTERVAL}
"""Environment of the `dask worker` processes the platform starts (make serve, compose)."""


def make_task_runner(rt: RuntimeConfig) -> DaskTaskRunner:
    """A DaskTaskRunner: an existing scheduler if `rt.dask_address` is set
    (over TLS with `rt.dask_tls`'s credentials), else a LocalCluster. Worker
    processes are used only with a Prefect server (ephemeral mode and process
    workers do not mix: ORCHESTRATION.md). A LocalCluster for `device: cuda`
    labels each worker with `GPU` = its task slots, so the fitting stages'
    GPU request (`stage_annotations`) finds a worker and never queues."""
    security = client_security(rt)
    if rt.dask_address:
        return DaskTaskRunner(address=rt.dask_address, client_kwargs={"security": security} if security else None)
    processes = rt.processes if rt.processes is not None else prefect_server_configured()
    kwargs = {"n_workers": rt.n_workers, "threads_per_worker": rt.threads_per_worker, "processes": processes,
              "dashboard_address": None}
    if processes:
        kwargs["host"] = "127.0.0.1"  # loopback only; in-process clusters use inproc://
    if rt.device == "cuda":
        kwargs["resources"] = {GPU_RESOURCE: rt.threads_per_worker}
    # The LocalCluster starts when the flow does, after this returns: set globally, not in a `with`
    # (a nanny hands its worker process this process's config).
    dask.config.set({"distributed.worker.profile.interval": WORKER_PROFILE_INTERVAL})
    return DaskTaskRunner(cluster_kwargs=kwargs)


def client_security(rt: RuntimeConfig) -> dict[str, Any] | None:
    """`distributed.Security` keyword arguments for the flow's Dask client, from
    the PEM files in `rt.dask_tls` (`TLS_FILES`); None without TLS. A tls://
    address without credentials, credentials without a tls:// address, and a
    missing file are errors naming the setting."""
    address = rt.dask_address or ""
    tls = address.startswith("tls://")
    if rt.dask_tls is None:
        if tls:
            raise ConfigError(f"runtime.dask_address {address} is a TLS address: set runtime.dask_tls to the folder "
                              f"with its {', '.join(TLS_FILES.values())} (python -m deployments.slurm --tls-dir)")
        return None
    if not tls:
        raise ConfigError(f"runtime.dask_tls is set ({rt.dask_tls}) but runtime.dask_address "
                          f"({rt.dask_address}) is not a tls:// address")
    folder = Path(rt.dask_tls).expanduser()
    files = {name: folder / file for name, file in TLS_FILES.items()}
    for path in files.values():
        if not path.is_file():
            raise ConfigError(f"runtime.dask_tls: {path}: no such file (the folder must hold "
                              f"{', '.join(TLS_FILES.values())})")
    return {"require_encryption": True, **{name: str(path) for name, path in files.items()}}


def stage_annotations(entry: StageEntry, rt: RuntimeConfig) -> dict[str, Any]:
    """The Dask annotations of one stage task: `{"resources": {"GPU": 1}}` for
    a fitting stage (`entry.device`) when `rt.device` is "cuda", else none
    ("cpu" and "auto" request nothing: such a task may run on any worker)."""
    if entry.device and rt.device == "cuda":
        return {"resources": {GPU_RESOURCE: 1}}
    return {}


def submit_stage(task: Task, entry: StageEntry, rt: RuntimeConfig, **parameters: Any) -> PrefectFuture:
    """`task.submit(**parameters)` with the stage's Dask annotations
    (`stage_annotations`); prefect-dask's client hands them to the scheduler."""
    with dask.annotate(**stage_annotations(entry, rt)):
        return task.submit(**parameters)


def torch_threads(rt: RuntimeConfig) -> int:
    """Torch threads per task by the flow host's rule: `rt.torch_threads`, else
    this host's cores / the LocalCluster's task slots (n_workers x
    threads_per_worker), at least 1. A stage task uses it only where it runs
    outside a Dask worker (`tasks.stages._set_torch_threads`)."""
    if rt.torch_threads is not None:
        return rt.torch_threads
    return max(1, (os.cpu_count() or 1) // max(1, rt.n_workers * rt.threads_per_worker))


def tracking_uri(rt: RuntimeConfig, ws: Workspace) -> str:
    ws.root.mkdir(parents=True, exist_ok=True)
    return rt.mlflow_tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or ws.mlflow_uri


def artifact_location(uri: str, ws: Workspace) -> str | None:
    """Where a new experiment keeps artifacts: in the workspace for a local
    sqlite store, the server's own artifact store otherwise."""
    return (ws.root / "mlartifacts").as_uri() if uri.startswith("sqlite:") else None


@dataclass
class RunRecord:
    """One row per stage task of a flow run: what ran and what was cached."""

    rows: list[dict] = field(default_factory=list)

    def add(self, sequence: str, stage: str, state: str, computed: bool | None, key: str = "",
            metrics: dict | None = None, error: str = "", summary: dict | None = None) -> None:
        cached = state == "Cached" or computed is False
        self.rows.append({"sequence": sequence, "stage": stage, "state": state,
                          "status": "failed" if error else ("cached" if cached else "ran"),
                          "key": key, "metrics": metrics or {}, "error": error, "summary": summary or {}})

    def executed(self) -> list[tuple[str, str]]:
        return [(r["sequence"], r["stage"]) for r in self.rows if r["status"] == "ran"]


def workspace_dirs(workspace: str | Path) -> Workspace:
    """The workspace, its folders made; a store of the flat pre-session layout is refused
    (`LegacyLayoutError`, saying how to migrate) before anything is written."""
    ws = Workspace(workspace)
    ws.check_layout()
    for d in (ws.root, ws.store_root, ws.results_dir):
        d.mkdir(parents=True, exist_ok=True)
    return ws
