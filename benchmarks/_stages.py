"""The upstream stages of the benchmarks that run the pipeline as plain
functions into a fresh store (benchmarks/annotate.py, benchmarks/ablation.py).

Both fit a simulated session. Before the fitting stages (calibration, pose,
shape, QA) they need each sequence's ingest, sync and init, made one of two
ways (`INIT_MODES`):

- "real": the pipeline's own ingest, sync and init stages
  (`egopressure.stages.*.run_*`), at the pipeline config's sections: what a
  workspace run gives, so the fit starts from init's real masks and pose;
- "groundtruth": the ground-truth stand-ins of tests/fit/sim_setup.py
  (ingest with one worker; sync from the simulator's timeline; init = the true
  masks and a HaMeR-like noisy pose). It isolates the fitting stages from the
  upstream ones; benchmarks label it as such wherever they print it.

`Clock` times each stage run (wall and process CPU seconds). benchmarks/ is
not a package: the scripts put this folder on `sys.path` (Python does so for
a script run directly) and import this module as `_stages`.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
INIT_MODES: tuple[str, ...] = ("real", "groundtruth")
"""The accepted `--init` values of the benchmarks (see the module docstring)."""


class Clock:
    """Wall and process-CPU seconds of each stage run (process CPU counts every thread)."""

    def __init__(self):
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    def run(self, key: str, fn):
        """fn() timed under `key` (seconds add up over repeated keys); returns its result."""
        c0, w0 = time.process_time(), time.perf_counter()
        r = fn()
        self.wall[key] = self.wall.get(key, 0.0) + time.perf_counter() - w0
        self.cpu[key] = self.cpu.get(key, 0.0) + time.process_time() - c0
        return r


@dataclass
class Upstream:
    """One sequence's ingest, sync and init in a fresh store."""

    name: str
    store: object
    """Its `egopressure.io.store.SequenceStore`."""
    ingest: object
    sync: object
    init: object
    """The three stages' `StageRef`s."""
    is_calibration: bool
    """The sequence is its participant's β-calibration routine (sequence.json)."""
    metrics: dict[str, dict] = field(default_factory=dict)
    """stage -> the stage's metrics (init mode "real" only; the stand-ins report none)."""


def run_upstream(session_dir: Path, store_root: Path, sequences: list[str] | None, init_mode: str, cfg,
                 clock: Clock | None = None) -> dict[str, Upstream]:
    """ingest, sync and init of `sequences` (None: every sequence) of the raw
    session `session_dir` into stores under `store_root` (a workspace's slots
    `store/<session>/<sequence>/`), the "real" stages at `cfg`'s (a
    `PipelineConfig`) ingest / sync / init sections, or the "groundtruth"
    stand-ins. `clock` times the real stages as `<sequence>/<stage>`."""
    from egopressure.io.raw import read_raw_session
    from egopressure.io.store import SequenceStore

    if init_mode not in INIT_MODES:
        raise ValueError(f"init mode: unknown {init_mode!r}; accepted: {', '.join(INIT_MODES)}")
    session = read_raw_session(session_dir)
    names = list(sequences) if sequences is not None else list(session.sequences)
    unknown = [n for n in names if n not in session.sequences]
    if unknown:
        raise ValueError(f"{session_dir}: no sequence {unknown} (sequences: {sorted(session.sequences)})")
    if init_mode == "groundtruth":
        if str(ROOT / "tests" / "fit") not in sys.path:
            sys.path.insert(0, str(ROOT / "tests" / "fit"))
        from sim_setup import prepare_session

        return {n: Upstream(n, s.store, s.ingest, s.sync, s.init, s.is_calibration)
                for n, s in prepare_session(session_dir, store_root, sequences=names).items()}

    from egopressure.stages.ingest import raw_ref, run_ingest
    from egopressure.stages.init import run_init
    from egopressure.stages.sync import run_sync

    clock = clock or Clock()
    out = {}
    for n in names:
        st = SequenceStore(store_root, n, session.session_id)
        ing = clock.run(f"{n}/ingest", lambda: run_ingest(st, raw_ref(session, n), cfg.ingest, session=session))
        syn = clock.run(f"{n}/sync", lambda: run_sync(st, ing.ref, cfg.sync))
        ini = clock.run(f"{n}/init", lambda: run_init(st, ing.ref, syn.ref, cfg.init))
        out[n] = Upstream(n, st, ing.ref, syn.ref, ini.ref, bool(session.sequences[n].meta.is_calibration),
                          {"ingest": dict(ing.metrics), "sync": dict(syn.metrics), "init": dict(ini.metrics)})
    return out
