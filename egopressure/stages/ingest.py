"""The ingest stage: one raw sequence (either layout of docs/raw-session.md)
-> the store's `ingest` file. The reading, validation and the file's layout:
`egopressure.io.ingest`."""

from __future__ import annotations

from pathlib import Path

from egopressure.io.ingest import IngestConfig, ingest_sequence
from egopressure.io.raw import RawSession
from egopressure.io.store import SequenceStore, StageWriter
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.stages.contract import RawRef, StageDef, StageResult

STAGE = StageDef("ingest", code=__name__, version="1")


def raw_ref(session: RawSession, sequence: str) -> RawRef:
    """The ingest stage's upstream: a raw sequence, keyed by its content."""
    return RawRef("raw-sequence", str(session.sequences[sequence].dir), session.sequence_key(sequence), sequence)


def run_ingest(store: SequenceStore, raw: RawRef, cfg: IngestConfig, session: RawSession | None = None,
               progress: Progress = NULL_PROGRESS) -> StageResult:
    """Ingest the raw sequence `raw` into `store` (see the module docstring)."""
    if session is None:
        from egopressure.io.raw import read_raw_session

        session = read_raw_session(Path(raw.path).parent)
    seq = session.sequences[raw.sequence]

    def compute(out: StageWriter) -> None:
        ingest_sequence(session, seq, cfg, out, progress)

    return STAGE.run(store, {"raw": raw}, cfg, compute)


__all__ = ["STAGE", "raw_ref", "run_ingest"]
