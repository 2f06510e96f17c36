"""Live progress of process-session runs: a table of sequences x stages that
`egopressure process`, `demo`, `rerun` and `backfill` keep on screen while
the runs go.

Everything on it comes from the Prefect API, so it is the same whether the
stages run in this process, on a Dask cluster or on a served deployment:

- each stage task run's state: pending (no task run yet, or Pending /
  Scheduled), running, retrying, ran (Completed), cached, failed (Failed,
  Crashed, Cancelled);
- while a stage runs, its progress artifact (`tasks.progress_artifacts`):
  `running 12/46`, the units the stage reports (frames, cameras).

Which runs: the process-session flow runs carrying a tag (`live_tag()`, put
on the runs this command starts through `prefect.tags`), or those under a
root flow run (a re-run's subflow, a backfill's runs). Which cells: the
stages the registry applies to each sequence of the sessions (`session_plan`);
a stage that does not apply to a sequence (β-calibration on a gesture) shows
as `-`.

On a terminal the table is redrawn in place (rich `Live`); otherwise (CI
logs, a pipe) one line is printed per stage that changes state.
"""

from __future__ import annotations

import contextvars
import threading
import time
import uuid
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.table import Table

from egopressure.stages.registry import STAGES
from tasks.progress_artifacts import parse_progress_text

PROCESS_FLOW = "process-session"

STATUS_STYLE = {"pending": "dim", "running": "yellow", "retrying": "magenta", "ran": "green", "cached": "cyan",
                "failed": "bold red"}

SHORT = {"tracking": "track", "calibration": "calib"}
"""Column headers shorter than the stage names, so the table fits more terminals."""

_STATE_STATUS = {"PENDING": "pending", "SCHEDULED": "pending", "PAUSED": "pending", "RUNNING": "running",
                 "COMPLETED": "ran", "FAILED": "failed", "CRASHED": "failed", "CANCELLED": "failed",
                 "CANCELLING": "failed"}


def task_status(state_type: str, state_name: str) -> str:
    """The board's status of a task run in state (type, name)."""
    if state_name == "Cached":
        return "cached"
    if state_name in ("AwaitingRetry", "Retrying"):
        return "retrying"
    return _STATE_STATUS.get(state_type, "pending")


def live_tag() -> str:
    """A tag unique to one command's runs."""
    return f"live:{uuid.uuid4().hex[:12]}"


def session_plan(session_dirs: Iterable[str | Path]) -> dict[str, list[str]]:
    """`<session>/<sequence>` -> the stages that apply to it, in pipeline
    order, for every sequence of the raw sessions (reads their JSON files)."""
    from egopressure.fit.calibration import calibration_plan
    from egopressure.io.raw import read_raw_session
    from egopressure.io.store import sequence_id

    plan: dict[str, list[str]] = {}
    for d in session_dirs:
        session = read_raw_session(d)
        cal = calibration_plan({n: s.meta for n, s in session.sequences.items()})
        for name in sorted(session.sequences, key=lambda n: (cal[n] != n, n)):
            plan[sequence_id(session.session_id, name)] = [s for s, e in STAGES.items() if e.applies_to(cal[name] == name)]
    return plan


def split_task_run_name(name: str) -> tuple[str, str] | None:
    """(stage, `<session>/<sequence>`) from a stage task run's name
    (`tasks.stages`: `<stage>-<session>/<sequence>`); None for other tasks."""
    stage, sep, sequence = name.partition("-")
    if not sep or stage not in STAGES or "/" not in sequence:
        return None
    return stage, sequence


@dataclass
class Cell:
    status: str = "pending"
    what: str = ""
    done: int | None = None
    total: int | None = None
    updated: float = 0.0
    """Task run's last state change, epoch seconds (the latest task run of a cell wins)."""

    def text(self) -> str:
        if self.status == "running" and self.total:
            return f"running {self.done}/{self.total}"
        return self.status


@dataclass
class Board:
    """The sequences x stages table (see the module docstring)."""

    plan: dict[str, list[str]] = field(default_factory=dict)
    cells: dict[tuple[str, str], Cell] = field(default_factory=dict)
    flow_runs: dict[str, str] = field(default_factory=dict)
    """Flow run id -> its state name."""
    started: float = field(default_factory=time.monotonic)

    def update(self, task_runs: Iterable, progress: Iterable = ()) -> list[tuple[str, str, str]]:
        """Take task runs and progress artifacts (Prefect API objects); returns
        the (sequence, stage, status) of every cell whose status changed."""
        changed = []
        running: dict[str, tuple[str, str]] = {}
        for tr in task_runs:
            where = split_task_run_name(tr.name)
            if where is None or tr.state is None:
                continue
            stage, sequence = where
            stamp = tr.state.timestamp.timestamp() if tr.state.timestamp else 0.0
            cell = self.cells.setdefault((sequence, stage), Cell())
            if stamp < cell.updated:
                continue  # an older task run of the same stage (an earlier flow run of the command)
            status = task_status(tr.state.type.value, tr.state.name)
            if status != cell.status:
                changed.append((sequence, stage, status))
            cell.status, cell.updated = status, stamp
            if status != "running":
                cell.done = cell.total = None
            else:
                running[str(tr.id)] = (sequence, stage)
        for art in progress:
            where = running.get(str(art.task_run_id))
            parsed = parse_progress_text(art.description)
            if where is not None and parsed is not None:
                cell = self.cells[where]
                cell.what, cell.done, cell.total = parsed
        return changed

    def sequences(self) -> list[str]:
        seen = {s for s, _ in self.cells}
        return list(self.plan) + sorted(seen - set(self.plan))

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for seq in self.sequences():
            for stage in self.plan.get(seq, [s for q, s in self.cells if q == seq]):
                st = self.cells.get((seq, stage), Cell()).status
                out[st] = out.get(st, 0) + 1
        return out

    def table(self, title: str = "") -> Table:
        elapsed = time.monotonic() - self.started
        counts = self.counts()
        summary = ", ".join(f"{counts[k]} {k}" for k in STATUS_STYLE if counts.get(k))
        sequences = self.sequences()
        sessions = {q.partition("/")[0] for q in sequences}
        one = next(iter(sessions)) if len(sessions) == 1 else None  # then rows show the bare sequence names
        head = f"{title}  {elapsed:.0f} s" + (f"  (session {one})" if one else "")
        t = Table(title=head, caption=summary or None)
        t.add_column("sequence", no_wrap=True)
        for stage in STAGES:
            t.add_column(SHORT.get(stage, stage), no_wrap=True)
        for seq in sequences:
            applies = self.plan.get(seq)
            row = []
            for stage in STAGES:
                cell = self.cells.get((seq, stage))
                if cell is None and applies is not None and stage not in applies:
                    row.append("[dim]-[/]")
                    continue
                cell = cell or Cell()
                row.append(f"[{STATUS_STYLE.get(cell.status, 'white')}]{cell.text()}[/]")
            t.add_row(seq.partition("/")[2] if one else seq, *row)
        return t


class RunSource:
    """The process-session flow runs a board follows: those carrying `tag`,
    or the process-session runs at or under `root` (one or two levels: a
    re-run's subflow, a backfill's runs)."""

    def __init__(self, tag: str | None = None, root: str | None = None):
        if (tag is None) == (root is None):
            raise ValueError("RunSource: give a tag or a root flow run id, not both")
        self.tag, self.root = tag, root

    def flow_runs(self, client) -> list:
        from prefect.client.schemas.filters import (FlowFilter, FlowFilterName, FlowRunFilter, FlowRunFilterId,
                                                    FlowRunFilterParentFlowRunId, FlowRunFilterTags)

        if self.tag is not None:
            return client.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=[PROCESS_FLOW])),
                                         flow_run_filter=FlowRunFilter(tags=FlowRunFilterTags(all_=[self.tag])))
        from prefect.exceptions import ObjectNotFound

        try:
            process_flow = client.read_flow_by_name(PROCESS_FLOW).id
        except ObjectNotFound:  # no process-session run anywhere yet
            return []
        seen: dict[str, object] = {}
        frontier = [self.root]
        for _ in range(3):  # the root, its children, theirs
            for r in client.read_flow_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=frontier))):
                seen[str(r.id)] = r
            children = client.read_flow_runs(flow_run_filter=FlowRunFilter(
                parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=frontier)))
            frontier = [c.id for c in children if str(c.id) not in seen]
            if not frontier:
                break
        return [r for r in seen.values() if r.flow_id == process_flow]


def poll_once(board: Board, source: RunSource, client) -> list[tuple[str, str, str]]:
    """One round of API reads into `board`; returns the cells that changed."""
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId, ArtifactFilterType, \
        FlowRunFilter, FlowRunFilterId

    runs = source.flow_runs(client)
    board.flow_runs = {str(r.id): (r.state.name if r.state else "?") for r in runs}
    if not runs:
        return []
    ids = [r.id for r in runs]
    task_runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=ids)))
    progress = client.read_artifacts(artifact_filter=ArtifactFilter(
        flow_run_id=ArtifactFilterFlowRunId(any_=ids), type=ArtifactFilterType(any_=["progress"])))
    return board.update(task_runs, progress)


class LiveProgress:
    """A background thread that polls the API every `interval_s` into a
    `Board` and shows it on `console` (see the module docstring). Use as a
    context manager around the command's runs; on exit it polls once more so
    the last table is the final one. A poll that fails (the API restarting)
    is retried on the next round: the board is a view and never stops a run."""

    def __init__(self, console: Console, title: str, plan: Mapping[str, list[str]] | None = None,
                 tag: str | None = None, root: str | None = None, interval_s: float = 1.0):
        self.console, self.title, self.interval_s = console, title, interval_s
        self.board = Board(plan=dict(plan or {}))
        self.tag = tag if tag is not None or root is not None else live_tag()
        self.source: RunSource | None = RunSource(tag=self.tag) if root is None else RunSource(root=root)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._live = None
        self.errors = 0

    def follow(self, root: str) -> None:
        """Follow the runs under flow run `root` from now on (a served run, once started)."""
        self.source = RunSource(root=str(root))

    def __enter__(self) -> "LiveProgress":
        _start_api()
        if self.console.is_terminal:
            from rich.live import Live

            self._live = Live(self.board.table(self.title), console=self.console, refresh_per_second=2,
                              transient=False)
            self._live.__enter__()
        context = contextvars.copy_context()  # the caller's Prefect settings (API URL) hold in the thread too
        self._thread = threading.Thread(target=context.run, args=(self._run,), name="live-progress", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self._poll()
        if self._live is not None:
            self._live.update(self.board.table(self.title))
            self._live.__exit__(*exc)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._poll()

    def _poll(self) -> None:
        from prefect.client.orchestration import get_client

        try:
            with get_client(sync_client=True) as client:
                changed = poll_once(self.board, self.source, client)
        except Exception:  # noqa: BLE001  (see the class docstring)
            self.errors += 1
            return
        if self._live is not None:
            self._live.update(self.board.table(self.title))
        else:
            elapsed = time.monotonic() - self.board.started
            for sequence, stage, status in changed:
                self.console.print(f"{elapsed:7.1f} s  {status:<8} {stage:<11} {sequence}", highlight=False,
                                   soft_wrap=True)


def _start_api() -> None:
    """Start Prefect's ephemeral API server here, before the polling thread
    and the flow both reach for it (the server's singleton has no lock), when
    no server is configured."""
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        client.api_healthcheck()


__all__ = ["Board", "Cell", "LiveProgress", "RunSource", "live_tag", "poll_once", "session_plan",
           "split_task_run_name", "task_status"]
