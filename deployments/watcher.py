"""The inbox watcher flow: one `process-session` run per new, complete session
in the inbox, never twice for the same session content.

Idempotency, in layers (any one of them suffices):
1. the ledger in the workspace (`deployments.inbox.Ledger`), keyed by session
   id + content key, checked before anything else;
2. the flow runs already in the API with the session's `session:`, `content:`
   and `inbox` tags;
3. a deterministic idempotency key on the created flow run
   (`inbox-<workspace>-<session>-<content>`): the Prefect server returns the
   existing run instead of creating a second one, even when two watchers race
   or the ledger write after a creation was lost;
and a file lock, so two watcher runs on one workspace never scan at once (no
deployment concurrency limit: its slot lease lives in the server's memory and
a server restart would leave the slot taken for good).

Recovery: a run the orchestration lost (CRASHED, or FAILED with the
`flows.failures.ORCHESTRATION_LOST` error: its stages could not reach the API
while the Prefect server restarted) is put back to Scheduled, the *same* flow
run, at most `max_recoveries` times (counted in its ledger entry). Its
published stages are cached, so nothing runs twice; a run that failed on its
data is left as it is.

This module imports Prefect and the inbox scanner only (no Dask, MLflow or
stage code): the watcher runs on a short interval and every run is a fresh
subprocess.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE

from deployments import prefect_api as api
from deployments.inbox import Candidate, Ledger, LedgerEntry, content_key, find_sessions
from deployments.names import CONFIG_ENV, PROCESS_DEPLOYMENT
from flows.failures import lost_by_orchestration
from flows.monitoring import session_id_of, session_tags


def service_config_dict() -> dict | None:
    """The service config YAML named by `$EGOPRESSURE_CONFIG` as a mapping
    (validated by the runs it is passed to), None if unset."""
    path = os.environ.get(CONFIG_ENV)
    if not path:
        return None
    import yaml

    return yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}


def inbox_idempotency_key(workspace: str | Path, session_id: str, content: str) -> str:
    """The flow-run idempotency key of (workspace, session id, content key)."""
    ws = hashlib.blake2b(str(Path(workspace).resolve()).encode(), digest_size=4).hexdigest()
    return f"inbox-{ws}-{session_id}-{content}"


@task(name="start-session", task_run_name="start-{candidate.path.name}", cache_policy=NO_CACHE, retries=2,
      retry_delay_seconds=3)
def start_session(candidate: Candidate, workspace: str, config: dict | None, deployment: str) -> dict:
    """Start one process-session run for a ready inbox session, unless the
    ledger or the API already knows this session content. Returns a row."""
    from prefect.deployments import run_deployment

    logger = get_run_logger()
    ledger = Ledger(workspace)
    seen = ledger.seen(candidate.snapshot)
    if seen is not None:
        sid, key = seen["session_id"], seen["content_key"]
    else:
        sid, key = session_id_of(candidate.path), content_key(candidate.path)
        ledger.remember(candidate.snapshot, sid, key)
    row = {"session": sid, "folder": candidate.path.name, "content": key[:12]}
    entry = ledger.get(sid, key)
    if entry is not None:
        return {**row, "action": "already started", "flow_run": entry.flow_run_name}
    tags = session_tags(candidate.path) + [f"content:{key[:12]}", "inbox"]
    idem = inbox_idempotency_key(workspace, sid, key)
    known = api.flow_runs(tags=[f"session:{sid}", f"content:{key[:12]}", "inbox"], flow_name="process-session",
                          limit=1)
    if known:
        fr, action = known[0], "found in the API"
    else:
        fr = run_deployment(deployment, parameters={"session_dir": str(candidate.path.resolve()),
                                                    "workspace": str(Path(workspace).resolve()),
                                                    "config": config},
                            flow_run_name=f"{sid}-{key[:8]}", tags=tags, idempotency_key=idem, timeout=0,
                            as_subflow=False)
        action = "started"
    ledger.record(LedgerEntry(sid, key, str(candidate.path.resolve()), str(fr.id), fr.name, deployment, tags=tags))
    logger.info(f"session {sid} ({candidate.path.name}, content {key[:12]}): {action} -> flow run {fr.name}")
    return {**row, "action": action, "flow_run": fr.name}


def _logger():
    from prefect.exceptions import MissingContextError

    try:
        return get_run_logger()
    except MissingContextError:  # called outside a flow run (the CLI, a test)
        import logging

        return logging.getLogger("egopressure.watcher")


def recover_lost_runs(workspace: str, max_recoveries: int = 2) -> list[dict]:
    """Put every ledgered run the orchestration lost back to Scheduled (see the
    module docstring). Returns one row per run put back."""
    from dataclasses import replace

    logger = _logger()
    ledger = Ledger(workspace)
    rows = []
    for entry in ledger.latest_per_session().values():
        if entry.recoveries >= max_recoveries:
            continue
        try:
            fr = api.read_flow_run(entry.flow_run_id)
        except Exception as exc:  # noqa: BLE001  (a run deleted from the API: nothing to put back)
            logger.warning(f"session {entry.session_id}: flow run {entry.flow_run_id} unreadable: {exc}")
            continue
        state = fr.state
        if state is None or not lost_by_orchestration(state.type.value, state.message):
            continue
        n = entry.recoveries + 1
        api.reschedule_flow_run(fr.id, f"put back by the inbox watcher ({n}/{max_recoveries}) after "
                                       f"{state.name}: {(state.message or '')[:200]}")
        ledger.record(replace(entry, recoveries=n))
        logger.warning(f"session {entry.session_id}: flow run {fr.name} was {state.name} (lost by the "
                       f"orchestration); put back to Scheduled ({n}/{max_recoveries})")
        rows.append({"session": entry.session_id, "folder": Path(entry.session_dir).name,
                     "content": entry.content_key[:12], "action": f"resubmitted after {state.name}",
                     "flow_run": fr.name})
    return rows


@flow(name="inbox-watcher", log_prints=True)
def inbox_watcher(inbox: str, workspace: str, config: dict[str, Any] | None = None, settle_seconds: float = 10.0,
                  deployment: str = PROCESS_DEPLOYMENT, max_recoveries: int = 2) -> list[dict]:
    """Start one `process-session` run per new, complete and stable session
    folder in `inbox` (see `deployments.inbox`); never the same session
    content twice. `config` (default: the service config) is passed to every
    run. Runs the orchestration lost are put back first (`recover_lost_runs`).
    Returns one row per session folder looked at (started / waiting / already
    started) and per run put back."""
    logger = get_run_logger()
    ledger = Ledger(workspace)
    rows: list[dict] = []
    if config is None:
        config = service_config_dict()
    with ledger.scan_lock() as mine:
        if not mine:
            logger.info("another watcher is scanning this workspace's inbox; nothing to do")
            return []
        try:
            rows += recover_lost_runs(workspace, max_recoveries)
        except Exception as exc:  # noqa: BLE001  (the scan for new sessions goes on)
            logger.error(f"could not check the started runs for lost ones: {type(exc).__name__}: {exc}")
        candidates = find_sessions(inbox, settle_seconds, skip=ledger.is_started)
        for c in candidates:
            if not c.ready:
                rows.append({"session": c.path.name, "folder": c.path.name, "content": "", "action": "waiting",
                             "flow_run": "", "reason": c.reason})
                logger.info(f"{c.path.name}: not ready: {c.reason}")
                continue
            try:
                rows.append(start_session(c, workspace, config, deployment))
            except Exception as exc:  # one session's trouble must not stop the others; retried next scan
                logger.error(f"{c.path.name}: could not start: {exc}")
                rows.append({"session": c.path.name, "folder": c.path.name, "content": "", "action": "error",
                             "flow_run": "", "reason": str(exc)})
    started = [r for r in rows if r["action"] == "started"]
    if rows:
        lines = ["| folder | session | content | action | flow run |", "|---|---|---|---|---|"]
        lines += [f"| {r['folder']} | {r['session']} | {r['content']} | {r['action']}"
                  f"{(': ' + r['reason']) if r.get('reason') else ''} | {r['flow_run']} |" for r in rows]
        create_markdown_artifact(markdown=f"# Inbox {inbox}\n\n{len(started)} started\n\n" + "\n".join(lines),
                                 key="inbox-watcher", description="sessions found in the inbox")
    logger.info(f"inbox {inbox}: {len(started)} started, {len(rows) - len(started)} other")
    return rows
