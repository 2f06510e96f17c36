"""One intake run per session content, whoever created it.

A session that arrives in the inbox can get a `process-session` run from two
places (deployments/watcher.py): the deployment trigger on its
`egopressure.session.complete` event, and the watcher's fallback, which
starts the run itself when a claim's event went unanswered for
`claim_grace_seconds`. Each path is idempotent on its own (the fallback's
idempotency key, the event's deterministic id), but not against the other:
across a Prefect server restart the client's events worker can deliver the
event long after the fallback started its run, and the trigger then creates
a second one. The server's `RunDeployment` action sets an idempotency key of
its own (automation, action, invocation), so nothing at creation can tell
the two apart.

So the run itself settles it, first thing: an intake run (one started with a
`content_key` parameter: the trigger's and the watcher's runs carry it, a run
started by hand or by a backfill does not) looks up the other runs of its
deployment with the same `session_dir` and `content_key`. If one was created
before it (ties: the smaller id) and was not cancelled, this run is the
duplicate: it ends at once as Cancelled, its message naming the run that
has the session. The earlier run is the one the ledger names in every order
the two paths can take but a true race (the trigger's run created within the
fallback's own look-up); a run the watcher recovers (put back to Scheduled
after the orchestration lost it) is still the earlier one, so a duplicate
never takes over from it.

Prefect only; no stage, Dask or MLflow code.
"""

from __future__ import annotations

import datetime as _dt
from typing import Any

INTAKE_WINDOW = _dt.timedelta(days=7)
"""How far back (expected start time) the look-up for an earlier run reaches."""


def _earlier(a, b) -> bool:
    """True if flow run `a` was created before flow run `b` (ties: the smaller id)."""
    return (a.created, str(a.id)) < (b.created, str(b.id))


def earlier_intake_run(me, candidates) -> Any | None:
    """The run among `candidates` (flow runs) that has `me`'s session content
    and came first, or None when `me` is the first. Same content: equal
    `session_dir` and `content_key` parameters (`me` must have a content key).
    Cancelled runs do not count (among them the duplicates this rule ended)."""
    params = me.parameters or {}
    key, folder = params.get("content_key"), params.get("session_dir")
    if not key:
        return None
    same = [fr for fr in candidates
            if str(fr.id) != str(me.id) and (fr.parameters or {}).get("content_key") == key
            and (fr.parameters or {}).get("session_dir") == folder
            and not (fr.state is not None and fr.state.is_cancelled())]
    first = min(same, key=lambda fr: (fr.created, str(fr.id)), default=None)
    return first if first is not None and _earlier(first, me) else None


def duplicate_of_current_run() -> Any | None:
    """For the flow run in progress: the earlier intake run of the same
    session content (`earlier_intake_run` over its deployment's runs), or
    None (also for a run outside a deployment or without a content key)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (FlowRunFilter, FlowRunFilterDeploymentId,
                                                FlowRunFilterExpectedStartTime)
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    if ctx is None or ctx.flow_run is None or ctx.flow_run.deployment_id is None:
        return None
    if not (ctx.flow_run.parameters or {}).get("content_key"):
        return None
    with get_client(sync_client=True) as c:
        me = c.read_flow_run(ctx.flow_run.id)
        after = (me.created or _dt.datetime.now(_dt.timezone.utc)) - INTAKE_WINDOW
        runs = c.read_flow_runs(flow_run_filter=FlowRunFilter(
            deployment_id=FlowRunFilterDeploymentId(any_=[me.deployment_id]),
            expected_start_time=FlowRunFilterExpectedStartTime(after_=after)), limit=200)
    return earlier_intake_run(me, runs)


def duplicate_state(session_dir: str, content_key: str | None):
    """The Cancelled state the flow run in progress ends with when it is a
    duplicate intake run (see the module docstring), else None. Logged."""
    if not content_key:
        return None
    first = duplicate_of_current_run()
    if first is None:
        return None
    from prefect import get_run_logger
    from prefect.states import Cancelled

    message = f"duplicate intake of {session_dir} (content {content_key[:12]}): flow run {first.name} ({first.id}) has it"
    get_run_logger().warning(message)
    return Cancelled(message=message)
