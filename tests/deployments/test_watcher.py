"""The inbox watcher's recovery of runs the orchestration lost
(deployments/watcher.py, flows/failures.py), on a real Prefect server."""

import httpx
import pytest

from deployments.inbox import Ledger, LedgerEntry
from flows.failures import ORCHESTRATION_LOST, failed_on_its_own, is_orchestration_error, lost_by_orchestration


def _raised_from(cause: BaseException) -> BaseException:
    try:
        try:
            raise cause
        except BaseException as inner:
            raise RuntimeError("stage task failed") from inner
    except RuntimeError as outer:
        return outer


def test_orchestration_errors_are_told_from_the_data_errors():
    from prefect.concurrency._asyncio import ConcurrencySlotAcquisitionError

    assert is_orchestration_error(_raised_from(httpx.ConnectError("All connection attempts failed")))
    assert is_orchestration_error(ConcurrencySlotAcquisitionError("Unable to acquire concurrency slots on ['tag:x']"))
    assert not is_orchestration_error(_raised_from(ValueError("cam-3/color/000002.jpg: truncated JPEG")))
    assert not is_orchestration_error(None)
    from prefect.states import Crashed, Failed, Pending

    data = _raised_from(ValueError("truncated"))
    assert failed_on_its_own(Failed(), data) and failed_on_its_own(None, data)
    assert not failed_on_its_own(Pending(name="NotReady"), data)  # never ran: its upstream decides
    assert not failed_on_its_own(Crashed(), data)
    assert not failed_on_its_own(Failed(), _raised_from(httpx.ReadTimeout("timed out")))
    assert lost_by_orchestration("CRASHED", None)
    assert lost_by_orchestration("FAILED", f"{ORCHESTRATION_LOST} (...): 1 sequence(s) failed: ...")
    assert not lost_by_orchestration("FAILED", "1 sequence(s) failed: p_1/ingest: truncated")
    assert not lost_by_orchestration("COMPLETED", ORCHESTRATION_LOST)


def test_lost_runs_are_put_back_once_each_and_data_failures_stay(prefect_server, tmp_path):
    from prefect import flow
    from prefect.states import Completed, Crashed, Failed

    from deployments import prefect_api as api
    from deployments.watcher import recover_lost_runs

    @flow(name="process-session")
    def stand_in():  # only its name: the runs are created directly in the API
        pass

    states = {"lost": Failed(message=f"{ORCHESTRATION_LOST} (no stage failed on its own; run it again): "
                                     "1 sequence(s) failed: p_1/pose: not run (state Pending)"),
              "crashed": Crashed(message="Flow run process exited with status code 1"),
              "corrupt": Failed(message="1 sequence(s) failed: p_1/ingest: cam-3/color/000002.jpg: truncated"),
              "done": Completed()}
    ledger = Ledger(tmp_path)
    ids = {}
    with api.client() as c:
        for sid, state in states.items():
            fr = c.create_flow_run(stand_in, name=f"{sid}-run", state=state)
            ids[sid] = str(fr.id)
            ledger.record(LedgerEntry(sid, "c0ffee", str(tmp_path / sid), str(fr.id), fr.name))

    rows = recover_lost_runs(str(tmp_path), max_recoveries=1)
    assert sorted(r["session"] for r in rows) == ["crashed", "lost"]
    got = {sid: api.read_flow_run(i).state for sid, i in ids.items()}
    assert got["lost"].type.value == "SCHEDULED" and got["crashed"].type.value == "SCHEDULED"
    assert "put back by the inbox watcher (1/1)" in got["lost"].message
    assert got["corrupt"].type.value == "FAILED" and got["done"].type.value == "COMPLETED"
    assert {e.session_id: e.recoveries for e in ledger.entries()} == {"lost": 1, "crashed": 1, "corrupt": 0,
                                                                     "done": 0}
    assert {e.session_id: e.flow_run_id for e in ledger.entries()} == ids  # the same runs, none created

    # lost again: the budget of one is spent, the run stays as it is
    with api.client() as c:
        c.set_flow_run_state(ids["lost"], states["lost"], force=True)
    assert recover_lost_runs(str(tmp_path), max_recoveries=1) == []
    assert api.read_flow_run(ids["lost"]).state.type.value == "FAILED"


@pytest.mark.parametrize("bad", ["{not json", '{"session_id": 1}'])
def test_an_unreadable_ledger_entry_is_skipped_by_the_recovery(prefect_server, tmp_path, bad):
    from deployments.watcher import recover_lost_runs

    (tmp_path / "inbox-ledger").mkdir()
    (tmp_path / "inbox-ledger" / "x--y.json").write_text(bad)
    assert recover_lost_runs(str(tmp_path)) == []
