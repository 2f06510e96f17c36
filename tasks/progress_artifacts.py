"""A stage's progress as a Prefect progress artifact of its task run.

A stage reports `advance(what, done, total)` (frames fitted, cameras
ingested); `ProgressArtifact` turns that into one progress artifact per task
run, keyed `progress-<stage>-<session>-<sequence>`, that the Prefect UI shows
as a bar on the task run and in the artifacts list, and that the CLI's live
table (`deployments.live`) reads back for its "running 12/46" cells. The
artifact is created on the first report and updated in place, at most every
`min_interval_s` and always on the last unit, so a stage that reports every
frame costs one API call per few seconds. Publishing never fails a stage: an
API error is logged once and further reports are dropped.
"""

from __future__ import annotations

import logging
import time
from typing import Any
from uuid import UUID

from egopressure.progress import Progress

log = logging.getLogger("egopressure.tasks")


def progress_key(stage: str, sequence: str) -> str:
    """The artifact key of `stage` on sequence id `<session>/<sequence>`."""
    from flows.monitoring import artifact_key

    return artifact_key("progress", f"{stage}-{sequence}")


def progress_text(what: str, done: int, total: int) -> str:
    """`init frames: 12/46`: the artifact's description, parsed back by `parse_progress_text`."""
    return f"{what}: {done}/{total}"


def parse_progress_text(text: str | None) -> tuple[str, int, int] | None:
    """(what, done, total) from `progress_text`'s output; None if it is not one."""
    if not text or ": " not in text:
        return None
    what, _, frac = text.rpartition(": ")
    done, _, total = frac.partition("/")
    try:
        return what, int(done), int(total)
    except ValueError:
        return None


class ProgressArtifact(Progress):
    """`advance` -> a Prefect progress artifact (percent done, description
    `what: done/total`); everything else is ignored. Call from a task run."""

    def __init__(self, key: str, strip_prefix: str = "", min_interval_s: float = 2.0, client: Any = None):
        self.key = key
        self.strip_prefix = strip_prefix
        """Removed from `what` (the stage's own name, which `Progress.child` put there)."""
        self.min_interval_s = min_interval_s
        self.client = client
        self.artifact_id: UUID | None = None
        self._last = 0.0
        self._broken = False

    def advance(self, what: str, done: int, total: int) -> None:
        if self._broken or total <= 0:
            return
        now = time.monotonic()
        if self.artifact_id is not None and done < total and now - self._last < self.min_interval_s:
            return
        self._last = now
        if self.strip_prefix and what.startswith(self.strip_prefix + "/"):
            what = what[len(self.strip_prefix) + 1:]
        percent = 100.0 * min(max(done, 0), total) / total
        text = progress_text(what, done, total)
        from prefect.artifacts import create_progress_artifact, update_progress_artifact

        try:
            if self.artifact_id is None:
                self.artifact_id = create_progress_artifact(percent, key=self.key, description=text)
            else:
                update_progress_artifact(self.artifact_id, percent, description=text, client=self.client)
        except Exception as exc:  # noqa: BLE001  (progress is a view: the stage goes on)
            self._broken = True
            log.warning(f"progress artifact {self.key}: not published ({type(exc).__name__}: {exc}); "
                        "the stage goes on without it")
