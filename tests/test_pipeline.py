"""The stage contract (egopressure.stages.contract): one writer per (sequence,
stage), and upstream files checked against the keys a stage was handed."""

from __future__ import annotations

import pytest


def test_concurrent_runs_of_one_stage_compute_it_once(tmp_path):
    """Three processes reach the same stage with the same key at once: one
    computes it, the others wait for its output and take it."""
    import multiprocessing as mp

    from stage_writers import computations, run_probe

    log = tmp_path / "computed.log"
    with mp.get_context("spawn").Pool(3) as pool:
        computed = pool.starmap(run_probe, [(str(tmp_path / "store"), "seq", str(log))] * 3)
    assert sorted(computed) == [False, False, True]
    assert len(computations(log)) == 1
    assert sorted(p.name for p in (tmp_path / "store").rglob("*")) == ["probe.h5", "seq", "sequence.h5"]


def test_a_stage_whose_upstream_was_replaced_fails_clearly_and_publishes_nothing(tmp_path):
    import numpy as np

    from egopressure.io.store import SequenceStore, StoreError
    from egopressure.stages.contract import StageDef, StageRef

    store = SequenceStore(tmp_path / "store", "seq")
    with store.publish("pose", "k-new") as out:
        out.h5["x"] = np.zeros(2)
    handed = StageRef("seq", "pose", "k-old", str(store.stage_path("pose")))
    ran = []
    with pytest.raises(StoreError, match=r"upstream 'pose' .*pose\.h5.* now holds key k-new.* k-old"):
        StageDef("shape", code="egopressure.stages.contract").run(store, {"pose": handed}, None, ran.append)
    assert ran == [] and not store.has("shape")
