"""Progress and metric reporting from the library, without importing any
orchestration or tracking library.

A stage receives a `Progress` and calls it; the Prefect task wrapper passes one
that forwards metrics to MLflow and progress to the Prefect logger, the CLI one
that drives a progress bar, tests a `RecordingProgress`.
"""

from __future__ import annotations

from dataclasses import dataclass, field


class Progress:
    """Sink for progress updates and metrics. The base class ignores everything."""

    def metric(self, name: str, value: float, step: int | None = None) -> None:
        """A scalar metric; `step` for per-iteration series (losses)."""

    def advance(self, what: str, done: int, total: int) -> None:
        """`done` of `total` units of `what` are finished."""

    def message(self, text: str) -> None:
        """A human-readable log line."""

    def artifact(self, path: str, kind: str = "") -> None:
        """A file worth keeping with the run (image, mesh, checkpoint)."""

    def flush(self) -> None:
        """Send whatever metrics are buffered now (before a checkpoint is written)."""

    def child(self, prefix: str) -> "Progress":
        """A view that prefixes metric names with `prefix/`."""
        return Prefixed(self, prefix)


NULL_PROGRESS = Progress()
"""A progress sink that ignores everything."""


@dataclass
class Prefixed(Progress):
    """`parent` with `prefix/` in front of every metric and progress name (`Progress.child`)."""

    parent: Progress
    prefix: str

    def metric(self, name: str, value: float, step: int | None = None) -> None:
        self.parent.metric(f"{self.prefix}/{name}", value, step)

    def advance(self, what: str, done: int, total: int) -> None:
        self.parent.advance(f"{self.prefix}/{what}", done, total)

    def message(self, text: str) -> None:
        self.parent.message(text)

    def artifact(self, path: str, kind: str = "") -> None:
        self.parent.artifact(path, kind)

    def flush(self) -> None:
        self.parent.flush()


class Tee(Progress):
    """Sends everything to each of `sinks` (e.g. MLflow and a Prefect progress artifact)."""

    def __init__(self, *sinks: Progress):
        self.sinks = sinks

    def metric(self, name: str, value: float, step: int | None = None) -> None:
        for s in self.sinks:
            s.metric(name, value, step)

    def advance(self, what: str, done: int, total: int) -> None:
        for s in self.sinks:
            s.advance(what, done, total)

    def message(self, text: str) -> None:
        for s in self.sinks:
            s.message(text)

    def artifact(self, path: str, kind: str = "") -> None:
        for s in self.sinks:
            s.artifact(path, kind)

    def flush(self) -> None:
        for s in self.sinks:
            s.flush()


@dataclass
class RecordingProgress(Progress):
    """Keeps everything it is told; for tests and for summaries."""

    metrics: list[tuple[str, float, int | None]] = field(default_factory=list)
    messages: list[str] = field(default_factory=list)
    artifacts: list[tuple[str, str]] = field(default_factory=list)
    advances: list[tuple[str, int, int]] = field(default_factory=list)

    def metric(self, name: str, value: float, step: int | None = None) -> None:
        self.metrics.append((name, float(value), step))

    def advance(self, what: str, done: int, total: int) -> None:
        self.advances.append((what, done, total))

    def message(self, text: str) -> None:
        self.messages.append(text)

    def artifact(self, path: str, kind: str = "") -> None:
        self.artifacts.append((path, kind))

    def series(self, name: str) -> list[float]:
        """Values of one metric in the order reported."""
        return [v for n, v, _ in self.metrics if n == name]
