"""Which failures of a flow run are the orchestration's, not the data's.

A `process-session` run whose stages failed only because the Prefect API (or
a Dask worker) went away, with no stage failing on its own, ends with an
error that starts with `ORCHESTRATION_LOST`. The inbox watcher puts such runs,
and crashed ones, back to Scheduled (`deployments.watcher.recover_lost_runs`);
a run that failed on its data (a corrupt frame, a failed fit) is left alone.

Imports nothing heavy: the watcher, which runs every minute, reads it.
"""

from __future__ import annotations

ORCHESTRATION_LOST = "orchestration lost"
"""Prefix of the error of a run that failed only because the orchestration did."""


def is_orchestration_error(exc: BaseException | None) -> bool:
    """True if `exc`, or an exception it was raised from, says the Prefect API
    was unreachable or refused the call with a server error (connection,
    timeout, 5xx, concurrency-slot acquisition), or a Dask worker died."""
    import httpx
    from prefect.concurrency._asyncio import ConcurrencySlotAcquisitionError
    from prefect.exceptions import PrefectHTTPStatusError

    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, (httpx.TransportError, ConcurrencySlotAcquisitionError)):
            return True
        if isinstance(exc, PrefectHTTPStatusError) and exc.response.status_code >= 500:
            return True
        if type(exc).__name__ in ("KilledWorker", "CommClosedError"):  # distributed, not imported here
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def failed_on_its_own(state, exc: BaseException | None) -> bool:
    """True if a stage task whose result raised `exc` failed by itself: it
    ran (its Prefect `state` is final), did not crash (Prefect's word for an
    infrastructure failure) and `exc` is no orchestration error."""
    if state is not None and (not state.is_final() or state.is_crashed()):
        return False
    return not is_orchestration_error(exc)


def lost_by_orchestration(state_type: str, message: str | None) -> bool:
    """True for a finished flow run the orchestration lost: CRASHED, or FAILED
    with an `ORCHESTRATION_LOST` error."""
    return state_type == "CRASHED" or (state_type == "FAILED" and ORCHESTRATION_LOST in (message or ""))
