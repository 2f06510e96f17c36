"""flows/intake.py earlier_intake_run: which of two intake runs of the same
session content is the duplicate (the decision; the served path is in
tests/deployments/test_intake.py)."""

from __future__ import annotations

import datetime as dt
from types import SimpleNamespace

from prefect.states import Cancelled, Completed, Running

from flows.intake import earlier_intake_run

T0 = dt.datetime(2026, 12, 24, 10, 0, tzinfo=dt.timezone.utc)


def run(rid: str, seconds: float, key: str | None = "abc123", folder: str = "/inbox/s1", state=None):
    params = {"session_dir": folder, "workspace": "/ws"}
    if key is not None:
        params["content_key"] = key
    return SimpleNamespace(id=rid, created=T0 + dt.timedelta(seconds=seconds), parameters=params,
                           state=state or Running())


def test_the_later_run_of_the_same_content_is_the_duplicate():
    first, second = run("a", 0), run("b", 5)
    assert earlier_intake_run(second, [first, second]) is first
    assert earlier_intake_run(first, [first, second]) is None


def test_same_creation_time_the_smaller_id_wins():
    a, b = run("a", 0), run("b", 0)
    assert earlier_intake_run(b, [a, b]) is a
    assert earlier_intake_run(a, [a, b]) is None


def test_other_content_other_folder_and_cancelled_runs_do_not_count():
    me = run("m", 10)
    assert earlier_intake_run(me, [run("x", 0, key="other"), me]) is None
    assert earlier_intake_run(me, [run("y", 0, folder="/inbox/s2"), me]) is None
    assert earlier_intake_run(me, [run("z", 0, state=Cancelled(message="duplicate intake")), me]) is None
    assert earlier_intake_run(me, [run("h", 0, key=None), me]) is None  # a run by hand is no intake run
    done = run("d", 0, state=Completed())
    assert earlier_intake_run(me, [done, me]) is done  # a finished first run still has the content


def test_a_run_without_a_content_key_is_never_a_duplicate():
    me = run("m", 10, key=None)
    assert earlier_intake_run(me, [run("a", 0, key=None), me]) is None
