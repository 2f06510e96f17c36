"""The service's flows: re-run with overrides, backfill, and `process_session`
with the service's task runner (the inbox watcher is `deployments.watcher`,
kept apart because it runs every minute and must import fast).

```
inbox-watcher/egopressure    scheduled: new complete sessions in the inbox ->
                             one process-session run each, never twice
process-session/egopressure  one raw session -> every stage of every sequence
rerun-session/egopressure    one session again with `--set stage.key=value`
                             overrides: only stages whose key changed execute
backfill/egopressure         every session of the workspace with a new config,
                             all submitted at once; process-session's
                             deployment concurrency limit queues them
```

The service config (a YAML file named by `EGOPRESSURE_CONFIG`, defaults if
unset) decides where tasks run: `runtime.dask_address` (an existing Dask
scheduler) or a LocalCluster. `process_session_service` is `process_session`
bound to that task runner, so a deployment run of it uses the same cluster as
`egopressure process --config lab.yaml` would.

All four are served by `deployments.serve` or deployed from `prefect.yaml`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact

from deployments import prefect_api as api
from deployments.inbox import Ledger
from deployments.names import CONFIG_ENV, DEPLOYMENT, PROCESS_DEPLOYMENT
from deployments.watcher import inbox_watcher
from egopressure.config import PipelineConfig, load_config
from egopressure.configbase import canonical_json, content_hash
from flows.monitoring import artifact_key, session_id_of, session_tags, tag_current_flow_run
from flows.process_session import process_session, run_process_session
from flows.runtime import make_task_runner


def service_config() -> PipelineConfig:
    """The service's config: the YAML file named by `$EGOPRESSURE_CONFIG`, or
    the defaults."""
    path = os.environ.get(CONFIG_ENV) or None
    return load_config(path)


def resolve_config(config: dict[str, Any] | None, overrides: list[str] | None) -> PipelineConfig:
    """`config` (a deployment parameter; None: the service config) with
    `overrides` on top."""
    if config is None:
        return load_config(os.environ.get(CONFIG_ENV) or None, list(overrides or []))
    return load_config(None, list(overrides or []), base=config)


def config_version(cfg: PipelineConfig) -> str:
    """A content hash of every stage section (runtime excluded): equal
    versions, equal stage configs."""
    return content_hash(canonical_json(cfg.stage_hashes()))


process_session_service = process_session.with_options(task_runner=make_task_runner(service_config().runtime))
"""`process_session` on the service's task runner (the prefect.yaml entrypoint)."""


# -- re-run with overrides -------------------------------------------------------


def resolve_session(session: str, workspace: str | Path) -> Path:
    """A session folder from a path, or from a session id / folder name the
    workspace's inbox ledger knows."""
    p = Path(session)
    if p.is_dir():
        return p.resolve()
    entry = Ledger(workspace).find_session(session)
    if entry is not None and Path(entry.session_dir).is_dir():
        return Path(entry.session_dir)
    raise FileNotFoundError(f"session {session!r}: not a folder, and the inbox ledger of {workspace} has no "
                            "session with that id whose folder still exists")


def ran_and_cached(rows: list[dict]) -> tuple[list[str], list[str]]:
    ran = [f"{r['sequence']}/{r['stage']}" for r in rows if r["status"] == "ran"]
    cached = [f"{r['sequence']}/{r['stage']}" for r in rows if r["status"] == "cached"]
    return ran, cached


@flow(name="rerun-session", log_prints=True)
def rerun_session(session: str, workspace: str, overrides: list[str] | None = None,
                  config: dict[str, Any] | None = None) -> list[dict]:
    """Re-process one session (a folder, or a session id from the inbox
    ledger) with `overrides` (`["pose.lr=0.003"]`) on top of `config`. Every
    stage is cached on its stage key, so only the stages whose key changed
    (the overridden stage and what depends on it) execute; the returned rows
    and the `rerun-<session>` artifact say which ran and which were cached."""
    logger = get_run_logger()
    session_dir = resolve_session(session, workspace)
    tag_current_flow_run(session_tags(session_dir) + ["rerun"])
    cfg = resolve_config(config, overrides)
    rows = run_process_session(session_dir, workspace, cfg)
    ran, cached = ran_and_cached(rows)
    sid = session_id_of(session_dir)
    md = [f"# Re-run of session {sid}", "", f"Overrides: `{' '.join(overrides or []) or '(none)'}`", "",
          f"**Ran ({len(ran)}):** {', '.join(ran) or 'nothing'}", "",
          f"**Cached ({len(cached)}):** {', '.join(cached) or 'nothing'}"]
    create_markdown_artifact(markdown="\n".join(md), key=artifact_key("rerun", sid),
                             description="which stages re-ran and which were cached")
    logger.info(f"rerun {sid}: ran {ran or 'nothing'}; cached {cached or 'nothing'}")
    return rows


# -- backfill -------------------------------------------------------------------


def backfill_targets(workspace: str | Path, sessions: list[str] | None) -> list[Path]:
    """The sessions to backfill: the given ones (folders or ids), else the
    latest content of every session the workspace's inbox ledger started
    whose folder still exists."""
    if sessions:
        return [resolve_session(s, workspace) for s in sessions]
    return [Path(e.session_dir) for e in Ledger(workspace).latest_per_session().values()
            if Path(e.session_dir).is_dir()]


@flow(name="backfill", log_prints=True)
def backfill(workspace: str, overrides: list[str] | None = None, config: dict[str, Any] | None = None,
             sessions: list[str] | None = None, deployment: str = PROCESS_DEPLOYMENT,
             timeout_seconds: float = 24 * 3600.0) -> list[dict]:
    """Re-process every session of the workspace (or `sessions`) with a new
    config version (`config` + `overrides`), as `process-session` deployment
    runs, all submitted at once: the deployment's concurrency limit (ENQUEUE,
    `egopressure serve --max-runs`) decides how many run at a time, and the
    server queues the rest. Each run is tagged `backfill` and
    `config:<version>`. Waits for all of them (at most `timeout_seconds`),
    then writes the `backfill-<version>` artifact, and fails if any run did
    not complete, naming each."""
    logger = get_run_logger()
    cfg = resolve_config(config, overrides)
    version = config_version(cfg)[:12]
    cfg_json = cfg.model_dump(mode="json")
    targets = backfill_targets(workspace, sessions)
    logger.info(f"backfill of {len(targets)} session(s) with config version {version}, all submitted at once "
                "(the process-session deployment's concurrency limit queues them)")
    started = {}
    for sdir in targets:
        fr = _start_backfill_run(deployment, sdir, workspace, cfg_json, version)
        started[str(fr.id)] = sdir
        logger.info(f"submitted {fr.name} ({fr.state.name if fr.state else '?'})")
    finished = wait_for_runs(list(started), timeout_seconds)
    rows = []
    for i, sdir in started.items():
        fr = finished[i]
        states = [t.state for t in api.task_states(i)]
        done = fr.state is not None and fr.state.is_final()
        rows.append({"session": session_id_of(sdir), "flow_run": fr.name,
                     "state": fr.state.name if done else f"not finished after {timeout_seconds:g} s "
                                                         f"({fr.state.name if fr.state else '?'})",
                     "ran": sum(s == "Completed" for s in states), "cached": states.count("Cached"),
                     "message": (fr.state.message or "") if done else ""})
    lines = ["| session | flow run | state | tasks ran | tasks cached |", "|---|---|---|---|---|"]
    lines += [f"| {r['session']} | {r['flow_run']} | {r['state']} | {r['ran']} | {r['cached']} |" for r in rows]
    create_markdown_artifact(markdown=f"# Backfill, config version {version}\n\n"
                             f"Overrides: `{' '.join(overrides or []) or '(none)'}`\n\n" + "\n".join(lines),
                             key=artifact_key("backfill", version), description="backfill runs")
    failed = [r for r in rows if r["state"] != "Completed"]
    if failed:
        raise RuntimeError(f"backfill: {len(failed)} of {len(rows)} run(s) did not complete: "
                           + "; ".join(f"{r['session']} ({r['flow_run']}): {r['state']} {r['message']}"
                                       for r in failed))
    return rows


def wait_for_runs(flow_run_ids: list[str], timeout_seconds: float) -> dict[str, Any]:
    """Wait for every flow run at once (`prefect.flow_runs.wait_for_flow_run`,
    concurrently: each follows its run's state events) and return
    {id: flow run}; a run still going after `timeout_seconds` is returned as
    it is then (its state not final)."""
    import asyncio
    from uuid import UUID

    from prefect.client.orchestration import get_client
    from prefect.exceptions import FlowRunWaitTimeout
    from prefect.flow_runs import wait_for_flow_run

    async def one(client, i: str):
        try:
            return await wait_for_flow_run(UUID(i), timeout=int(timeout_seconds), client=client)
        except FlowRunWaitTimeout:
            return await client.read_flow_run(UUID(i))

    async def all_of():
        async with get_client() as client:
            runs = await asyncio.gather(*(one(client, i) for i in flow_run_ids))
        return dict(zip(flow_run_ids, runs))

    from prefect.utilities.asyncutils import run_coro_as_sync

    return run_coro_as_sync(all_of())


def _start_backfill_run(deployment: str, session_dir: Path, workspace: str, cfg_json: dict, version: str):
    from prefect.deployments import run_deployment

    sid = session_id_of(session_dir)
    return run_deployment(deployment, parameters={"session_dir": str(session_dir), "workspace":
                                                  str(Path(workspace).resolve()), "config": cfg_json},
                          flow_run_name=f"backfill-{sid}-{version[:8]}",
                          tags=session_tags(session_dir) + ["backfill", f"config:{version}"], timeout=0,
                          as_subflow=True)


__all__ = ["DEPLOYMENT", "PROCESS_DEPLOYMENT", "backfill", "inbox_watcher", "process_session_service",
           "rerun_session", "service_config"]
