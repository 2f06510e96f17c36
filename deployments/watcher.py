"""Intake: one `process-session` run per new, complete session in the inbox,
never twice for the same session content. Two ways in, one set of checks:

- **events** (first): `InboxObserver`, a watchdog observer on the inbox run by
  the service (`deployments.serve`), hands every folder that something
  changed in to `inbox.SettleTracker`; once a folder passes the scan's
  completeness and settle checks, `emit_session_complete` claims it in the
  ledger and emits `egopressure.session.complete` (session folder, id and
  content key in the resource and payload). The process-session
  deployment's trigger (`session_complete_trigger`, in serve.py and
  prefect.yaml) starts the run within a second or two.
- **polling** (the fallback): the `inbox-watcher` flow scans every 60 s, starts
  whatever no event announced, and resolves the claims the events left: it
  finds the triggered run (`resolve_claims`), names and tags it like its own
  runs, and starts the run itself for a claim whose event went unanswered for
  `claim_grace_seconds`.

Idempotency, in layers (any one of them suffices):
1. the ledger in the workspace (`deployments.inbox.Ledger`), keyed by session
   id + content key, checked before anything else; the emitter writes its
   claim *before* the event, so a later scan never starts that content again;
2. the flow runs already in the API with the session's `session:`, `content:`
   and `inbox` tags (a triggered run gets them when it is resolved);
3. a deterministic idempotency key on the flow run the watcher creates
   (`inbox-<workspace>-<session>-<content>`): the Prefect server returns the
   existing run instead of creating a second one, even when two watchers race
   or the ledger write after a creation was lost;
and a file lock, so two watcher runs (or a scan and the emitter) never decide
on one workspace at once. The lock is the file's, not a deployment
concurrency limit on the watcher: the watcher must keep scanning whatever the
server's slot bookkeeping says (see docs/operations.md, "Idempotency", on
leases and server restarts).

Recovery: a run the orchestration lost (CRASHED, or FAILED with the
`flows.failures.ORCHESTRATION_LOST` error: its stages could not reach the API
while the Prefect server restarted) is put back to Scheduled, the *same* flow
run, at most `max_recoveries` times (counted in its ledger entry). Its
published stages are cached, so nothing runs twice; a run that failed on its
data is left as it is.

This module imports Prefect and the inbox scanner only (no Dask, MLflow or
stage code; watchdog only inside `InboxObserver`): the watcher runs on a short
interval and every run is a fresh subprocess.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE

from deployments import prefect_api as api
from deployments.inbox import (Candidate, Ledger, LedgerEntry, SettleTracker, content_key, find_sessions,
                               session_folder_of)
from deployments.names import (CONFIG_ENV, PROCESS_DEPLOYMENT, SESSION_COMPLETE_EVENT, SESSION_RESOURCE_PREFIX,
                               WORKSPACE_LABEL)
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


def _identify(candidate: Candidate, ledger: Ledger) -> tuple[str, str]:
    """(session id, content key) of a ready candidate; the content is hashed
    only for a folder state the ledger has not seen."""
    seen = ledger.seen(candidate.snapshot)
    if seen is not None:
        return seen["session_id"], seen["content_key"]
    sid, key = session_id_of(candidate.path), content_key(candidate.path)
    ledger.remember(candidate.snapshot, sid, key)
    return sid, key


def inbox_run_tags(session_dir: str | Path, content: str) -> list[str]:
    """The tags of an inbox run: the session's, `content:<key[:12]>` and `inbox`
    (what layer 2 looks up)."""
    return session_tags(session_dir) + [f"content:{content[:12]}", "inbox"]


def inbox_run_name(session_id: str, content: str) -> str:
    return f"{session_id}-{content[:8]}"


def _known_run(sid: str, key: str):
    """Layer 2: a process-session run already tagged with this content."""
    known = api.flow_runs(tags=[f"session:{sid}", f"content:{key[:12]}", "inbox"], flow_name="process-session",
                          limit=1)
    return known[0] if known else None


def _start_run(candidate_path: Path, sid: str, key: str, workspace: str, config: dict | None, deployment: str):
    """Create the process-session run (layer 3: the idempotency key)."""
    from prefect.deployments import run_deployment

    return run_deployment(deployment, parameters={"session_dir": str(candidate_path.resolve()),
                                                  "workspace": str(Path(workspace).resolve()), "config": config,
                                                  "content_key": key},
                          flow_run_name=inbox_run_name(sid, key), tags=inbox_run_tags(candidate_path, key),
                          idempotency_key=inbox_idempotency_key(workspace, sid, key), timeout=0, as_subflow=False)


@task(name="start-session", task_run_name="start-{candidate.path.name}", cache_policy=NO_CACHE, retries=2,
      retry_delay_seconds=3)
def start_session(candidate: Candidate, workspace: str, config: dict | None, deployment: str) -> dict:
    """Start one process-session run for a ready inbox session, unless the
    ledger or the API already knows this session content. Returns a row."""
    logger = get_run_logger()
    ledger = Ledger(workspace)
    sid, key = _identify(candidate, ledger)
    row = {"session": sid, "folder": candidate.path.name, "content": key[:12]}
    entry = ledger.get(sid, key)
    if entry is not None:
        return {**row, "action": "already started", "flow_run": entry.flow_run_name or "(triggered)"}
    fr = _known_run(sid, key)
    action = "found in the API"
    if fr is None:
        fr, action = _start_run(candidate.path, sid, key, workspace, config, deployment), "started"
    tags = inbox_run_tags(candidate.path, key)
    ledger.record(LedgerEntry(sid, key, str(candidate.path.resolve()), str(fr.id), fr.name, deployment, tags=tags))
    logger.info(f"session {sid} ({candidate.path.name}, content {key[:12]}): {action} -> flow run {fr.name}")
    return {**row, "action": action, "flow_run": fr.name}


# -- events: the emitter, the trigger, and the claims they leave -----------------


def session_event_id(workspace: str | Path, session_id: str, content: str) -> uuid.UUID:
    """The event id of (workspace, session id, content key): one per content,
    derived from the run's idempotency key."""
    return uuid.uuid5(uuid.NAMESPACE_URL, inbox_idempotency_key(workspace, session_id, content))


def session_complete_trigger(workspace: str | Path, enabled: bool = True):
    """The process-session deployment's trigger: a run per
    `egopressure.session.complete` event of `workspace` (absolute path;
    matched on the event's `egopressure.workspace` label, so one server can
    serve several workspaces), with the event's session folder as
    `session_dir` and its content key as `content_key` (so a late event
    never processes the content twice: `flows.intake`). The run's other
    parameters are the deployment's (`workspace`; no `config`: the run reads
    the service config)."""
    from prefect.events import DeploymentEventTrigger

    ws = str(Path(workspace).resolve())
    return DeploymentEventTrigger(
        name=f"process-session on {SESSION_COMPLETE_EVENT} ({ws})", enabled=enabled,
        description="start process-session for a session the inbox observer announced (deployments/watcher.py)",
        expect={SESSION_COMPLETE_EVENT}, match={"prefect.resource.id": f"{SESSION_RESOURCE_PREFIX}*",
                                                WORKSPACE_LABEL: ws},
        parameters={"session_dir": "{{ event.payload.session_dir }}",
                    "content_key": "{{ event.payload.content_key }}"})


def emit_session_complete(candidate: Candidate, workspace: str | Path, deployment: str = PROCESS_DEPLOYMENT,
                          emit: Callable[..., Any] | None = None,
                          lookup: Callable[[str, str], Any] | None = None) -> dict:
    """Announce a *ready* candidate (it passed `check_ready` and the second
    look: `find_sessions` or `SettleTracker`) once per content: under the
    ledger's lock, unless the ledger or the API already knows the content,
    write a claim (a ledger entry without a flow run) and then emit
    `egopressure.session.complete` with a deterministic event id. Returns a
    row whose action is "announced", "already started", "found in the API"
    or "busy" (a scan holds the lock: try again shortly). `emit` defaults to
    `prefect.events.emit_event`, `lookup(session id, content key)` (layer 2)
    the API query for a run tagged with that content."""
    if not candidate.ready:
        raise ValueError(f"{candidate.path}: not ready ({candidate.reason}); only a ready session is announced")
    if emit is None:
        from prefect.events import emit_event as emit
    ledger = Ledger(workspace)
    ws = str(Path(workspace).resolve())
    with ledger.scan_lock() as mine:
        if not mine:
            return {"session": candidate.path.name, "folder": candidate.path.name, "content": "", "action": "busy",
                    "flow_run": ""}
        sid, key = _identify(candidate, ledger)
        row = {"session": sid, "folder": candidate.path.name, "content": key[:12]}
        entry = ledger.get(sid, key)
        if entry is not None:
            return {**row, "action": "already started", "flow_run": entry.flow_run_name}
        fr = (lookup or _known_run)(sid, key)
        tags = inbox_run_tags(candidate.path, key)
        path = str(candidate.path.resolve())
        if fr is not None:
            ledger.record(LedgerEntry(sid, key, path, str(fr.id), fr.name, deployment, tags=tags))
            return {**row, "action": "found in the API", "flow_run": fr.name}
        eid = session_event_id(ws, sid, key)
        ledger.record(LedgerEntry(sid, key, path, "", "", deployment, tags=tags, event_id=str(eid)))
        emit(event=SESSION_COMPLETE_EVENT,
             resource={"prefect.resource.id": f"{SESSION_RESOURCE_PREFIX}{sid}", "prefect.resource.name": sid,
                       WORKSPACE_LABEL: ws, "egopressure.session-dir": path, "egopressure.content-key": key},
             payload={"session_dir": path, "session_id": sid, "content_key": key, "workspace": ws,
                      "folder": candidate.path.name, "files": len(candidate.snapshot.files)},
             id=eid)
    _logger().info(f"session {sid} ({candidate.path.name}, content {key[:12]}): announced ({SESSION_COMPLETE_EVENT} "
                   f"{eid})")
    return {**row, "action": "announced", "flow_run": "", "content_key": key}


def _parse_utc(stamp: str) -> _dt.datetime:
    try:
        t = _dt.datetime.fromisoformat(stamp)
    except ValueError:
        return _dt.datetime.now(_dt.timezone.utc)
    return t if t.tzinfo else t.replace(tzinfo=_dt.timezone.utc)


def find_triggered_run(entry: LedgerEntry, deployment: str, taken: set[str]):
    """The run the deployment trigger created for a claim: the earliest run of
    `deployment` whose `session_dir` parameter is the claim's folder,
    expected to start after the claim was written (1 min of clock slack),
    and not already another entry's (`taken`: flow run ids). None if none."""
    from prefect.client.schemas.filters import (FlowRunFilter, FlowRunFilterDeploymentId,
                                                FlowRunFilterExpectedStartTime)
    from prefect.client.schemas.sorting import FlowRunSort

    after = _parse_utc(entry.started_utc) - _dt.timedelta(minutes=1)
    with api.client() as c:
        dep = c.read_deployment_by_name(deployment)
        runs = c.read_flow_runs(flow_run_filter=FlowRunFilter(
            deployment_id=FlowRunFilterDeploymentId(any_=[dep.id]),
            expected_start_time=FlowRunFilterExpectedStartTime(after_=after)),
            sort=FlowRunSort.EXPECTED_START_TIME_ASC, limit=200)
    for fr in runs:
        if (fr.parameters or {}).get("session_dir") == entry.session_dir and str(fr.id) not in taken:
            return fr
    return None


def adopt_triggered_run(entry: LedgerEntry, fr, ledger: Ledger) -> LedgerEntry:
    """Complete a claim with its triggered run: the ledger entry gets the run,
    the run the inbox name and tags (so layer 2 finds it too)."""
    from dataclasses import replace

    name = inbox_run_name(entry.session_id, entry.content_key)
    tags = sorted(set(fr.tags or []) | set(entry.tags))
    with api.client() as c:
        c.update_flow_run(fr.id, name=name, tags=tags)
    done = replace(entry, flow_run_id=str(fr.id), flow_run_name=name)
    ledger.record(done)
    return done


def adopt_claim(workspace: str | Path, session_id: str, content: str,
                deployment: str = PROCESS_DEPLOYMENT) -> LedgerEntry | None:
    """Adopt the triggered run of one claim if it exists yet (no fallback):
    the completed entry, or None while there is no run."""
    ledger = Ledger(workspace)
    entry = ledger.get(session_id, content)
    if entry is None or not entry.claimed:
        return entry
    taken = {e.flow_run_id for e in ledger.entries() if e.flow_run_id}
    fr = find_triggered_run(entry, deployment, taken)
    return adopt_triggered_run(entry, fr, ledger) if fr is not None else None


def resolve_claims(workspace: str, deployment: str = PROCESS_DEPLOYMENT, config: dict | None = None,
                   grace_seconds: float = 120.0, now: _dt.datetime | None = None) -> list[dict]:
    """Settle every claim of the ledger (see the module docstring): adopt the
    run its event triggered, or, once the claim is `grace_seconds` old with
    no such run (the event was lost, the trigger is disabled), start the run
    as a scan does. Returns one row per claim looked at."""
    logger = _logger()
    ledger = Ledger(workspace)
    entries = ledger.entries()
    taken = {e.flow_run_id for e in entries if e.flow_run_id}
    now = now or _dt.datetime.now(_dt.timezone.utc)
    rows = []
    for entry in (e for e in entries if e.claimed):
        row = {"session": entry.session_id, "folder": Path(entry.session_dir).name,
               "content": entry.content_key[:12]}
        fr = find_triggered_run(entry, deployment, taken)
        if fr is not None:
            done = adopt_triggered_run(entry, fr, ledger)
            taken.add(done.flow_run_id)
            rows.append({**row, "action": "triggered by its event", "flow_run": done.flow_run_name})
            logger.info(f"session {entry.session_id}: its event started flow run {done.flow_run_name}")
            continue
        age = (now - _parse_utc(entry.started_utc)).total_seconds()
        if age < grace_seconds or not Path(entry.session_dir).is_dir():
            rows.append({**row, "action": "waiting for its trigger", "flow_run": "",
                         "reason": f"announced {age:.0f} s ago" if Path(entry.session_dir).is_dir()
                         else f"announced {age:.0f} s ago; its folder {entry.session_dir} is gone"})
            continue
        from dataclasses import replace

        fr = _start_run(Path(entry.session_dir), entry.session_id, entry.content_key, workspace, config,
                        entry.deployment or deployment)
        ledger.record(replace(entry, flow_run_id=str(fr.id), flow_run_name=fr.name))
        taken.add(str(fr.id))
        logger.warning(f"session {entry.session_id}: no run {age:.0f} s after its event; started {fr.name}")
        rows.append({**row, "action": "started (event unanswered)", "flow_run": fr.name})
    return rows


class InboxObserver:
    """The event emitter: a watchdog observer on `inbox` (recursive) and a
    thread that applies `SettleTracker` to the folders it names and announces
    each ready one (`emit_session_complete`). Folders already in the inbox
    when it starts are looked at once, so a restart of the service misses
    nothing the scan would not also find. `start()` / `stop()`; all times
    in seconds."""

    def __init__(self, inbox: str | Path, workspace: str | Path, settle_seconds: float = 10.0,
                 deployment: str = PROCESS_DEPLOYMENT, emit: Callable[..., Any] | None = None,
                 lookup: Callable[[str, str], Any] | None = None, busy_retry_s: float = 2.0,
                 adopt_within_s: float | None = 60.0):
        self.inbox = Path(inbox).resolve()
        self.workspace = str(Path(workspace).resolve())
        self.deployment = deployment
        self.emit = emit
        self.lookup = lookup
        self.busy_retry_s = busy_retry_s
        self.adopt_within_s = adopt_within_s
        """How long after an announcement to look for the triggered run (once a
        second) and adopt it, so it carries the inbox name and tags at once
        (None: leave it to the scan's `resolve_claims`)."""
        self._adopt: dict[tuple[str, str], float] = {}
        self.tracker = SettleTracker(settle_seconds, skip=Ledger(self.workspace).is_started)
        self.rows: list[dict] = []
        """Every announcement's row (what `emit_session_complete` returned), oldest first."""
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._observer = None
        self._thread: threading.Thread | None = None

    def notice(self, path: str | Path) -> None:
        """A file-system event at `path` (anything under the inbox)."""
        d = session_folder_of(self.inbox, path)
        if d is None:
            return
        with self._lock:
            self.tracker.notice(d, time.time())  # wall clock: compared with file mtimes
        self._wake.set()

    def start(self) -> InboxObserver:
        from watchdog.events import FileSystemEventHandler
        from watchdog.observers import Observer

        owner = self

        class _Handler(FileSystemEventHandler):
            def on_any_event(self, event):
                if event.event_type in ("opened", "closed_no_write"):
                    return
                owner.notice(event.src_path)
                if getattr(event, "dest_path", ""):
                    owner.notice(event.dest_path)

        self.inbox.mkdir(parents=True, exist_ok=True)
        self._observer = Observer()
        self._observer.schedule(_Handler(), str(self.inbox), recursive=True)
        self._observer.start()
        for d in sorted(p for p in self.inbox.iterdir() if p.is_dir() and not p.name.startswith(".")):
            self.notice(d)
        self._thread = threading.Thread(target=self._loop, name="egopressure-inbox-observer", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._observer is not None:
            self._observer.stop()
            self._observer.join(timeout)
        if self._thread is not None:
            self._thread.join(timeout)

    def _adopt_pending(self, logger) -> None:
        for (sid, key), deadline in list(self._adopt.items()):
            try:
                entry = adopt_claim(self.workspace, sid, key, self.deployment)
            except Exception as exc:  # noqa: BLE001  (the scan adopts it later)
                logger.warning(f"inbox observer: session {sid}: triggered run not adopted yet: {exc}")
                entry = None
            if entry is not None:
                logger.info(f"inbox observer: session {sid}: its event started flow run {entry.flow_run_name}")
            if entry is not None or time.time() > deadline:
                del self._adopt[(sid, key)]

    def _loop(self) -> None:
        logger = _logger()
        while not self._stop.is_set():
            now = time.time()
            with self._lock:
                due = self.tracker.due(now)
                nxt = self.tracker.next_due()
            for d in due:
                try:
                    with self._lock:
                        c = self.tracker.check(d, time.time())
                    if not c.ready:
                        continue
                    row = emit_session_complete(c, self.workspace, self.deployment, emit=self.emit,
                                                lookup=self.lookup)
                    if row["action"] == "busy":
                        with self._lock:
                            self.tracker.retry(d, time.time() + self.busy_retry_s)
                        continue
                    self.rows.append(row)
                    if row["action"] == "announced" and self.adopt_within_s:
                        self._adopt[(row["session"], row["content_key"])] = time.time() + self.adopt_within_s
                except Exception as exc:  # noqa: BLE001  (the 60 s scan picks the session up instead)
                    logger.error(f"inbox observer: {d.name}: {type(exc).__name__}: {exc}")
            self._adopt_pending(logger)
            timeout = 1.0 if nxt is None else min(1.0, max(0.05, nxt - time.time()))
            self._wake.wait(timeout)
            self._wake.clear()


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
        if entry.claimed or entry.recoveries >= max_recoveries:  # a claim has no run yet: resolve_claims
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
                  deployment: str = PROCESS_DEPLOYMENT, max_recoveries: int = 2,
                  claim_grace_seconds: float = 120.0) -> list[dict]:
    """Start one `process-session` run per new, complete and stable session
    folder in `inbox` (see `deployments.inbox`); never the same session
    content twice. `config` (default: the service config) is passed to every
    run. First the claims of announced sessions are resolved
    (`resolve_claims`: their triggered run adopted, or started here once a
    claim is `claim_grace_seconds` old without one), then runs the
    orchestration lost are put back (`recover_lost_runs`). Returns one row per
    session folder looked at (started / waiting / already started), per
    claim and per run put back."""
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
            rows += resolve_claims(workspace, deployment, config, claim_grace_seconds)
        except Exception as exc:  # noqa: BLE001  (the next scan tries again)
            logger.error(f"could not resolve the announced sessions' runs: {type(exc).__name__}: {exc}")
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


def observe(argv: list[str] | None = None) -> None:
    """`python -m deployments.watcher --inbox I --workspace W [--settle S]`:
    the inbox observer alone, for a work-pool setup (prefect.yaml), where no
    `egopressure serve` process runs it. Needs PREFECT_API_URL; runs until
    interrupted (SIGINT or SIGTERM)."""
    import argparse
    import signal

    p = argparse.ArgumentParser(prog="python -m deployments.watcher", description=observe.__doc__.split("\n")[0])
    p.add_argument("--inbox", type=Path, required=True)
    p.add_argument("--workspace", type=Path, required=True)
    p.add_argument("--settle", type=float, default=10.0, help="seconds a session's files must be unchanged")
    a = p.parse_args(argv)
    if not api.api_url():
        p.error("PREFECT_API_URL is not set: the events go to a Prefect server")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    obs = InboxObserver(a.inbox, a.workspace, a.settle).start()
    print(f"watching {obs.inbox} for complete sessions (settle {a.settle:g} s)", flush=True)
    try:
        while not stop.wait(1.0):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        obs.stop()


if __name__ == "__main__":
    observe()
