"""A probe stage for the one-writer tests (tests/test_pipeline.py): importable
by name, so that spawned processes can run it."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from egopressure.io.store import SequenceStore
from egopressure.stages.contract import StageDef

PROBE = StageDef("probe", code="egopressure.stages.contract", version="1")


def run_probe(store_root: str, sequence: str, log: str, hold_s: float = 1.0) -> bool:
    """Run the probe stage: its compute appends this pid to `log`, holds
    `hold_s` and writes one array. Returns whether this call computed it."""

    def compute(out):
        with open(log, "a") as f:
            f.write(f"{os.getpid()}\n")
        time.sleep(hold_s)
        out.h5["value"] = np.arange(3)

    return PROBE.run(SequenceStore(store_root, sequence), {}, None, compute).computed


def computations(log: str | Path) -> list[str]:
    p = Path(log)
    return p.read_text().split() if p.is_file() else []
