"""Small, synchronous reads of the Prefect API: flow runs by tag, the states of
a run's task runs, waiting for runs to finish. Used by the service flows, the
`egopressure status / rerun / backfill` commands and the tests."""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from uuid import UUID

TERMINAL = {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}


def api_url() -> str | None:
    """The configured Prefect API URL (None: no server, ephemeral mode)."""
    from prefect.settings import PREFECT_API_URL

    return PREFECT_API_URL.value() or None


def client():
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def flow_runs(tags: Iterable[str] = (), flow_name: str | None = None, idempotency_key: str | None = None,
              limit: int = 200, newest_first: bool = True, states: Iterable[str] = ()) -> list:
    """Flow runs carrying all of `tags` (of flow `flow_name`, with
    `idempotency_key`, in one of the state types `states` such as
    "COMPLETED", if given). Scheduled runs of an interval deployment lie in
    the future: newest first by expected start time puts them first."""
    from prefect.client.schemas.filters import (FlowFilter, FlowFilterName, FlowRunFilter,
                                                FlowRunFilterIdempotencyKey, FlowRunFilterState,
                                                FlowRunFilterStateType, FlowRunFilterTags)
    from prefect.client.schemas.objects import StateType
    from prefect.client.schemas.sorting import FlowRunSort

    tags, states = list(tags), [StateType(s) for s in states]
    run_filter = FlowRunFilter(
        tags=FlowRunFilterTags(all_=tags) if tags else None,
        idempotency_key=FlowRunFilterIdempotencyKey(any_=[idempotency_key]) if idempotency_key else None,
        state=FlowRunFilterState(type=FlowRunFilterStateType(any_=states)) if states else None)
    flow_filter = FlowFilter(name=FlowFilterName(any_=[flow_name])) if flow_name else None
    with client() as c:
        return c.read_flow_runs(flow_filter=flow_filter, flow_run_filter=run_filter, limit=limit,
                                sort=FlowRunSort.EXPECTED_START_TIME_DESC if newest_first
                                else FlowRunSort.EXPECTED_START_TIME_ASC)


def read_flow_run(flow_run_id: UUID | str):
    with client() as c:
        return c.read_flow_run(UUID(str(flow_run_id)))


def reschedule_flow_run(flow_run_id: UUID | str, message: str) -> None:
    """Put a finished flow run back to Scheduled (what the UI's "Retry" does):
    the deployment's runner or worker picks the same run up again."""
    from prefect.states import Scheduled

    with client() as c:
        c.set_flow_run_state(UUID(str(flow_run_id)), Scheduled(message=message), force=True)


@dataclass(frozen=True)
class TaskState:
    name: str
    state: str
    """The state's name: Completed, Cached, Failed, ..."""
    tags: tuple[str, ...]
    run_count: int
    seconds: float = 0.0
    """Time spent running (Prefect's total_run_time)."""


def task_states(flow_run_id: UUID | str) -> list[TaskState]:
    """Every task run of a flow run (sorted by name)."""
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    with client() as c:
        runs = c.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[UUID(str(flow_run_id))])))
    return sorted((TaskState(r.name, r.state.name if r.state else "?", tuple(sorted(r.tags or [])), r.run_count,
                             r.total_run_time.total_seconds() if r.total_run_time else 0.0)
                   for r in runs), key=lambda t: t.name)


def artifacts(flow_run_id: UUID | str) -> list:
    """Artifacts a flow run created."""
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    with client() as c:
        return c.read_artifacts(artifact_filter=ArtifactFilter(
            flow_run_id=ArtifactFilterFlowRunId(any_=[UUID(str(flow_run_id))])))


def wait_for_flow_runs(ids: Sequence[UUID | str], timeout: float = 600, poll: float = 2.0) -> list:
    """Block until every flow run in `ids` is in a terminal state; returns
    them in order. Raises TimeoutError naming the runs still going."""
    deadline = time.monotonic() + timeout
    pending = {str(i) for i in ids}
    done: dict[str, object] = {}
    while True:
        for i in list(pending):
            fr = read_flow_run(i)
            if fr.state is not None and fr.state.type.value in TERMINAL:
                done[i] = fr
                pending.discard(i)
        if not pending:
            return [done[str(i)] for i in ids]
        if time.monotonic() > deadline:
            raise TimeoutError(f"flow runs still not finished after {timeout:.0f} s: {', '.join(sorted(pending))}")
        time.sleep(poll)


def tag_value(tags: Iterable[str], prefix: str) -> list[str]:
    """Values of `prefix:value` tags."""
    return sorted(t.split(":", 1)[1] for t in tags if t.startswith(prefix + ":"))


def child_flow_runs(parent_flow_run_id: UUID | str) -> list:
    """Subflow runs of a flow run (e.g. the process-session run of a re-run)."""
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId

    with client() as c:
        return c.read_flow_runs(flow_run_filter=FlowRunFilter(
            parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[UUID(str(parent_flow_run_id))])))


def deployment_exists(name: str) -> bool:
    """True if the API knows deployment `flow/deployment`."""
    from prefect.exceptions import ObjectNotFound

    try:
        with client() as c:
            c.read_deployment_by_name(name)
        return True
    except ObjectNotFound:
        return False
