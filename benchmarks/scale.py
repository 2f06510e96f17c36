"""How process_session scales from one Dask worker to two, and what the
orchestration costs per sequence.

    .venv/bin/python benchmarks/scale.py [--sequences 8] [--repeats 3]

Setup (not timed): a real Prefect server and MLflow server on 127.0.0.1 (the
workers log to MLflow over HTTP, as in production), one simulated session with
`--sequences` sequences (the simulator's "tiny" preset, relabelled into
distinct participants), and a Dask LocalCluster of 1 and then 2 single-thread
worker processes with the stage modules already imported.

Timed, median over `--repeats`, each into a fresh workspace (no cache hits):
- direct: every stage of every sequence called as a plain function, one after
  the other, in this process, on one torch thread: the work itself, with the
  budget of one single-thread worker;
- 1 worker / 2 workers: `run_process_session` against the cluster, whole flow
  run (MLflow runs, task runs, result records, artifacts, HTML report).

Figures: speed-up = 1 worker / 2 workers; orchestration overhead per sequence
= (1 worker - direct) / sequences. Targets: speed-up >= 1.7 on 2 cores,
overhead < 2 s. The machine may be shared: medians and ratios, and the load
average is printed beside them.

Prints a table, then as the last line one JSON object of the figures.

Measured 2026-12-24, `--sequences 4 --repeats 1` (two participants, each a
calibration routine + an index press; every stage at the quick preset), idle
2-core machine, one run each (docs/performance.md, "Orchestration overhead"):

| code | direct s | 1 worker s | 2 workers s | speed-up | overhead s/seq |
|---|---|---|---|---|---|
| before (direct on 2 threads, as the issue measured) | 124.8* | 159.6* | 110.4* | 1.45 | 8.7 |
| before, direct on 1 thread (the fair baseline) | 33.5 | 58.5 | 39.3 | 1.49 | 6.25 |
| untagged task runs, 100 ms worker profiler | 29.0 | 50.4 | 37.3 | 1.35 | 5.37 |

(* the issue's figures, an older HEAD with heavier stages.) Neither target
is met; the breakdown of what is left is in docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")


PRESET = "quick"
"""Every stage at the quick preset's optimisation budget (configs/presets/quick.yaml): the
orchestration is what is measured."""


def build_session(root: Path, n_sequences: int) -> Path:
    """One raw session of `n_sequences` sequences: the simulator's "tiny"
    session (two sequences) relabelled as participants p_001, p_002, ..."""
    from egopressure.synth import sim_preset, simulate_session

    base = simulate_session(root / "base", sim_preset("tiny", seed=11))
    names = json.loads((base / "session.json").read_text())["sequences"]
    out = root / "session"
    shutil.copytree(base / "rig", out / "rig")
    sequences = []
    for i in range(n_sequences):
        name = names[i % len(names)]
        new = name.replace("p_001_", f"p_{1 + i // len(names):03d}_", 1)
        shutil.copytree(base / name, out / new, copy_function=os.link)
        meta = json.loads((base / name / "sequence.json").read_text())
        meta["participant"]["id"] = new[:5]
        meta["participant"]["sequence_name"] = new
        (out / new / "sequence.json").unlink()
        (out / new / "sequence.json").write_text(json.dumps(meta))
        sequences.append(new)
    session = json.loads((base / "session.json").read_text())
    session.update(session="scale-bench", sequences=sequences)
    (out / "session.json").write_text(json.dumps(session))
    n_files = sum(1 for p in out.rglob("*") if p.is_file())
    (out / "COMPLETE").write_text(json.dumps({"written_utc": session["created_utc"], "files": n_files}))
    return out


def run_direct(session_dir: Path, store_root: Path) -> float:
    """Every stage of every sequence as plain functions, serially, in the
    flow's order (calibration sequences first, their betas to the others),
    on one torch thread: the budget of the one single-thread worker that the
    overhead is measured against (on 2 threads the stages' own thread pools
    would make the work itself faster, and that gap would read as overhead)."""
    from egopressure.config import load_config

    import torch

    cfg = load_config(overrides=["ingest.workers=1"], preset=PRESET)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the budget of one single-thread worker (`run_flow`: runtime.torch_threads=1)
    try:
        return _run_direct(session_dir, store_root, cfg)
    finally:
        torch.set_num_threads(threads)


def _run_direct(session_dir: Path, store_root: Path, cfg) -> float:
    from egopressure.fit.calibration import calibration_plan
    from egopressure.io.raw import read_raw_session
    from egopressure.io.store import SequenceStore
    from egopressure.stages.ingest import raw_ref
    from egopressure.stages.qa import groundtruth_for
    from egopressure.stages.registry import STAGES, stages_for

    t0 = time.perf_counter()
    session = read_raw_session(session_dir)
    plan = calibration_plan({n: s.meta for n, s in session.sequences.items()})
    done: dict[str, dict] = {}
    for name in sorted(session.sequences, key=lambda n: plan[n] != n):
        store = SequenceStore(store_root, name)
        results: dict = {}
        for st in stages_for(plan[name] == name):
            entry = STAGES[st]
            up = {}
            for u in entry.upstream:
                if u == "raw":
                    up[u] = raw_ref(session, name)
                elif u == "calibration":
                    up[u] = done[plan[name]]["calibration"].ref if plan[name] else None
                elif u == "groundtruth":
                    up[u] = groundtruth_for(raw=raw_ref(session, name))
                else:
                    up[u] = results[u].ref
            results[st] = entry.run(store, **up, cfg=cfg.section(entry.section))
        done[name] = results
    return time.perf_counter() - t0


def run_flow(session_dir: Path, workspace: Path, address: str, mlflow_uri: str) -> float:
    from egopressure.config import load_config
    from flows.process_session import run_process_session

    cfg = load_config(overrides=[f"runtime.dask_address={address}", f"runtime.mlflow_tracking_uri={mlflow_uri}",
                                 "runtime.torch_threads=1", "ingest.workers=1"], preset=PRESET)
    t0 = time.perf_counter()
    rows = run_process_session(session_dir, workspace, cfg)
    dt = time.perf_counter() - t0
    bad = [r for r in rows if r["status"] != "ran"]
    if bad:
        raise RuntimeError(f"benchmark run did not compute every stage: {bad[:3]}")
    return dt


def start_servers(run_dir: Path):
    """A Prefect and an MLflow server on free loopback ports (PID-tracked)."""
    import socket
    import urllib.request

    from deployments.service import MLFLOW_SERVER_ENV, Service

    def free() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    svc = Service(run_dir)
    pp, mp = free(), free()
    bin_ = Path(sys.executable).parent
    env = {"PREFECT_HOME": str(run_dir / "prefect"), "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    prefect = svc.spawn("prefect", [str(bin_ / "prefect"), "server", "start", "--host", "127.0.0.1", "--port",
                                    str(pp)], env)
    mlflow = svc.spawn("mlflow", [str(bin_ / "mlflow"), "server", "--backend-store-uri",
                                  f"sqlite:///{run_dir / 'mlflow.db'}", "--artifacts-destination",
                                  str(run_dir / "artifacts"), "--host", "127.0.0.1", "--port", str(mp),
                                  "--workers", "1"], MLFLOW_SERVER_ENV)

    def ok(url):
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    svc.wait_healthy(prefect, lambda: ok(f"http://127.0.0.1:{pp}/api/health"), 240)
    svc.wait_healthy(mlflow, lambda: ok(f"http://127.0.0.1:{mp}/health"), 240)
    return svc, f"http://127.0.0.1:{pp}/api", f"http://127.0.0.1:{mp}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args(argv)

    root = Path(tempfile.mkdtemp(prefix="egopressure-scale-"))
    svc = None
    try:
        print(f"setting up in {root} ...", flush=True)
        svc, api, mlflow_uri = start_servers(root / "run")
        os.environ["PREFECT_API_URL"] = api
        from prefect.settings import PREFECT_API_URL, temporary_settings

        session = build_session(root, a.sequences)
        from distributed import Client, LocalCluster

        times: dict[str, list[float]] = {"direct": [], "1 worker": [], "2 workers": []}
        run_direct(session, root / "warm-direct")  # imports and page cache, untimed
        for r in range(a.repeats):
            times["direct"].append(run_direct(session, root / f"direct-{r}"))
        import dask

        from flows.runtime import WORKER_PROFILE_INTERVAL

        dask.config.set({"distributed.worker.profile.interval": WORKER_PROFILE_INTERVAL})  # the platform's workers
        with temporary_settings({PREFECT_API_URL: api}):
            for n, label in ((1, "1 worker"), (2, "2 workers")):
                with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, Client(cluster) as client:
                    client.run(lambda: __import__("tasks.stages") and None)
                    run_flow(session, root / f"warm-{n}", cluster.scheduler_address, mlflow_uri)  # untimed warm-up
                    for r in range(a.repeats):
                        times[label].append(run_flow(session, root / f"ws-{n}-{r}", cluster.scheduler_address,
                                                     mlflow_uri))
        med = {k: statistics.median(v) for k, v in times.items()}
        speedup = med["1 worker"] / med["2 workers"]
        overhead = (med["1 worker"] - med["direct"]) / a.sequences
        load = os.getloadavg()[0]
        print()
        print(f"{'':<12}{'median s':>10}{'per seq s':>11}   runs (s)")
        for k, v in times.items():
            print(f"{k:<12}{med[k]:>10.2f}{med[k] / a.sequences:>11.2f}   {', '.join(f'{x:.2f}' for x in v)}")
        print(f"\n{a.sequences} sequences, {a.repeats} repeats, {os.cpu_count()} cores, load average {load:.1f}")
        print(f"speed-up 1 -> 2 workers: {speedup:.2f}x (target >= 1.7)")
        print(f"orchestration overhead per sequence: {overhead:.2f} s (target < 2)")
        print(json.dumps({"n_sequences": a.sequences, "repeats": a.repeats, "direct_s": round(med["direct"], 3),
                          "one_worker_s": round(med["1 worker"], 3), "two_workers_s": round(med["2 workers"], 3),
                          "speedup_x": round(speedup, 3), "overhead_per_sequence_s": round(overhead, 3),
                          "load_average_1min": round(load, 2), "cpu_count": os.cpu_count()}))
        return 0
    finally:
        if svc is not None:
            svc.stop()
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
