"""What every flow needs to run: the Dask task runner from the runtime config,
the MLflow tracking URI, and the per-run record of which stages ran."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from prefect_dask import DaskTaskRunner

from egopressure.config import RuntimeConfig
from egopressure.io.store import Workspace


def prefect_server_configured() -> bool:
    """True when flows report to a Prefect API server (not the ephemeral one)."""
    from prefect.settings import PREFECT_API_URL

    return bool(PREFECT_API_URL.value())


def make_task_runner(rt: RuntimeConfig) -> DaskTaskRunner:
    """A DaskTaskRunner: an existing scheduler if `rt.dask_address` is set,
    else a LocalCluster. Worker processes are used only with a Prefect server
    (ephemeral mode and process workers do not mix: ORCHESTRATION.md)."""
    if rt.dask_address:
        return DaskTaskRunner(address=rt.dask_address)
    processes = rt.processes if rt.processes is not None else prefect_server_configured()
    kwargs = {"n_workers": rt.n_workers, "threads_per_worker": rt.threads_per_worker, "processes": processes,
              "dashboard_address": None}
    if processes:
        kwargs["host"] = "127.0.0.1"  # loopback only; in-process clusters use inproc://
    return DaskTaskRunner(cluster_kwargs=kwargs)


def torch_threads(rt: RuntimeConfig) -> int:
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

    def markdown(self) -> str:
        lines = ["| sequence | stage | status | key |", "|---|---|---|---|"]
        for r in self.rows:
            lines.append(f"| {r['sequence']} | {r['stage']} | {r['status']}"
                         f"{(': ' + r['error'][:80]) if r['error'] else ''} | {r['key'][:12]} |")
        return "\n".join(lines)


def workspace_dirs(workspace: str | Path) -> Workspace:
    """The workspace, its folders made; a store of the flat pre-session layout is refused
    (`LegacyLayoutError`, saying how to migrate) before anything is written."""
    ws = Workspace(workspace)
    ws.check_layout()
    for d in (ws.root, ws.store_root, ws.results_dir):
        d.mkdir(parents=True, exist_ok=True)
    return ws
