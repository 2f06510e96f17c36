"""Two flow runs over one session at once, one with a changed pose config, on
the lab's Prefect, MLflow and Dask workers: one writer per (session, sequence,
stage) at a time, each stage key computed once, and no published file that
mixes the two configs' inputs."""

from __future__ import annotations

import threading

import pytest

from egopressure.config import load_config
from egopressure.io.store import Workspace
from egopressure.stages.contract import stage_key
from egopressure.stages.registry import STAGES
from flows.process_session import run_process_session

pytestmark = [pytest.mark.services, pytest.mark.slow]

PARTICIPANT = 304
REPLACED = "another run replaced it"
"""What a stage says when a concurrent run replaced an upstream file it was handed (`check_upstream`)."""


def test_concurrent_runs_compute_each_key_once_and_never_mix(lab, tmp_path):
    session = lab.session("s304", PARTICIPANT, into=tmp_path)
    ws_dir = tmp_path / "ws"
    base = [f"runtime.mlflow_tracking_uri={lab.env['MLFLOW_TRACKING_URI']}", "runtime.torch_threads=1",
            f"runtime.mlflow_experiment=concurrent-{tmp_path.name}", f"runtime.dask_address={lab.scheduler.url}"]
    configs = {"a": load_config(preset="quick", overrides=base),
               "b": load_config(preset="quick", overrides=base + ["pose.weight_temporal=0.004"])}
    rows, errors = {}, {}

    def run(name):
        try:
            rows[name] = run_process_session(session, ws_dir, configs[name])
        except Exception as exc:  # noqa: BLE001 - checked below
            errors[name] = exc

    threads = [threading.Thread(target=run, args=(n,)) for n in configs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=900)
    assert not any(t.is_alive() for t in threads)
    for name, exc in errors.items():  # a run may only fail because the other replaced a file it was handed
        assert REPLACED in str(exc), (name, exc)
    assert rows, errors  # at least one run completed

    # every (sequence, stage, key) that ran, ran once: equal keys are shared, computed by one of the two runs
    ran = [(r["sequence"], r["stage"], r["key"]) for rs in rows.values() for r in rs if r["status"] == "ran"]
    assert len(ran) == len(set(ran)), sorted(ran)
    if len(rows) == 2:
        keys = {n: {(r["sequence"], r["stage"]): r["key"] for r in rs} for n, rs in rows.items()}
        same = {k for k in keys["a"] if keys["a"][k] == keys["b"].get(k)}
        assert {s for _, s in same} >= {"ingest", "sync", "tracking", "init"}  # upstream of the pose change
        assert not {s for _, s in set(keys["a"]) - same} - {"calibration", "pose", "shape", "qa", "export"}
        for seq_stage in same:
            assert sum((*seq_stage, keys["a"][seq_stage]) == r for r in ran) == 1, seq_stage

    # every published file: its key is the stage key of the upstream keys and config it records (no file is
    # another config's output under this one's key), and, where both runs completed, one of the runs' keys
    ws = Workspace(ws_dir)
    reported = {(r["sequence"], r["stage"], r["key"]) for rs in rows.values() for r in rs}
    for seq in ws.sequences():
        store = ws.sequence(seq)
        for stage in store.stages():
            info = store.info(stage)
            order = [u for u in STAGES[stage].upstream if u in info.upstream]
            assert info.key == stage_key(stage, [info.upstream[u] for u in order], info.config,
                                         info.code_version), (seq, stage)
            if not errors:
                assert (store.sequence, stage, info.key) in reported, (seq, stage)
