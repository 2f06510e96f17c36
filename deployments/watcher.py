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


@flow(name="inbox-watcher", log_prints=True)
def inbox_watcher(inbox: str, workspace: str, config: dict[str, Any] | None = None, settle_seconds: float = 10.0,
                  deployment: str = PROCESS_DEPLOYMENT) -> list[dict]:
    """Start one `process-session` run per new, complete and stable session
    folder in `inbox` (see `deployments.inbox`); never the same session
    content twice. `config` (default: the service config) is passed to every
    run. Returns one row per
    session folder looked at (started / waiting / already started)."""
    logger = get_run_logger()
    ledger = Ledger(workspace)
    rows: list[dict] = []
    if config is None:
        config = service_config_dict()
    with ledger.scan_lock() as mine:
        if not mine:
            logger.info("another watcher is scanning this workspace's inbox; nothing to do")
            return []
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
