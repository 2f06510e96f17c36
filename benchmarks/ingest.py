"""Ingest throughput and cached re-run speed.

On one simulated raw sequence, in one run:
- plain file copy of the sequence folder (the I/O ceiling),
- decoding every image once with OpenCV, single-threaded (the unavoidable work
  of a validating ingest),
- the ingest stage (decode + validate + HDF5 write, thread pool),
and on the whole session: `process_session` cold, then fully cached, and an
empty flow on the same task runner (Prefect + cluster start-up) as the baseline
of the re-run ratio.

    .venv/bin/python benchmarks/ingest.py [--repeats 3] [--frames 60]

Targets: ingest >= 0.7 x the decode-only rate (both cores); (cold - empty) /
(cached - empty) >= 20.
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

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")


def _size(files) -> int:
    return sum(f.stat().st_size for f in files)


def bench_copy(seq_dir: Path, tmp: Path) -> float:
    dst = tmp / f"copy-{time.perf_counter_ns()}"
    t = time.perf_counter()
    shutil.copytree(seq_dir, dst)
    dt = time.perf_counter() - t
    shutil.rmtree(dst)
    return dt


def bench_decode(files: list[Path]) -> float:
    t = time.perf_counter()
    for f in files:
        data = np.fromfile(f, np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        assert img is not None
    return time.perf_counter() - t


def bench_ingest(session, name: str, tmp: Path) -> float:
    from egopressure.io.ingest import IngestConfig, raw_ref, run_ingest
    from egopressure.io.store import Workspace

    ws = Workspace(tmp / f"ws-{time.perf_counter_ns()}")
    t = time.perf_counter()
    res = run_ingest(ws.sequence(name), raw_ref(session, name), IngestConfig(), session)
    dt = time.perf_counter() - t
    assert res.computed
    shutil.rmtree(ws.root)
    return dt


def bench_flows(session_dir: Path, tmp: Path) -> dict:
    from prefect import flow

    from egopressure.config import load_config
    from flows.process_session import run_process_session
    from flows.runtime import make_task_runner

    cfg = load_config()

    @flow(name="empty-flow")
    def empty_flow() -> int:
        return 0

    t = time.perf_counter()
    empty_flow.with_options(task_runner=make_task_runner(cfg.runtime))()
    empty = time.perf_counter() - t
    ws = tmp / "ws-flow"
    t = time.perf_counter()
    rows = run_process_session(session_dir, ws, cfg)
    cold = time.perf_counter() - t
    assert {r["status"] for r in rows} == {"ran"}, rows
    cached_times = []
    for _ in range(2):
        t = time.perf_counter()
        rows = run_process_session(session_dir, ws, cfg)
        cached_times.append(time.perf_counter() - t)
        assert {r["status"] for r in rows} == {"cached"}
    t = time.perf_counter()
    empty_flow.with_options(task_runner=make_task_runner(cfg.runtime))()
    empty = min(empty, time.perf_counter() - t)
    cached = statistics.median(cached_times)
    stages = sorted({r["stage"] for r in rows})
    return {"empty": empty, "cold": cold, "cached": cached, "stages": stages}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=60, help="frames per simulated sequence")
    ap.add_argument("--session", type=Path, default=None, help="use an existing raw session")
    ap.add_argument("--no-flows", action="store_true", help="skip the process_session timings")
    args = ap.parse_args()

    from egopressure.io.raw import read_raw_session

    with tempfile.TemporaryDirectory(prefix="bench-ingest-") as d:
        tmp = Path(d)
        session_dir = args.session
        if session_dir is None:
            from egopressure.synth.config import sim_preset
            from egopressure.synth.session import simulate_session

            session_dir = tmp / "session"
            print(f"simulating a session ({args.frames} frames per sequence) ...", flush=True)
            simulate_session(session_dir, sim_preset("demo", frames_per_sequence=args.frames))
        session = read_raw_session(session_dir)
        name = next(n for n, s in session.sequences.items() if not s.meta.is_calibration)
        seq = session.sequences[name]
        images = [p for p in seq.files() if p.suffix in (".jpg", ".png")]
        total_mb = _size(seq.files()) / 1e6
        image_mb = _size(images) / 1e6

        copy = statistics.median(bench_copy(seq.dir, tmp) for _ in range(args.repeats))
        decode = statistics.median(bench_decode(images) for _ in range(args.repeats))
        ingest = statistics.median(bench_ingest(session, name, tmp) for _ in range(args.repeats))
        fig = {
            "sequence_mb": round(total_mb, 2),
            "images": len(images),
            "copy_mb_per_s": round(total_mb / copy, 1),
            "decode_only_mb_per_s": round(image_mb / decode, 1),
            "ingest_mb_per_s": round(total_mb / ingest, 1),
            "ingest_vs_decode_ratio": round((total_mb / ingest) / (image_mb / decode), 2),
            "cpu_count": os.cpu_count(),
        }
        rows = [("file copy (I/O ceiling)", copy, fig["copy_mb_per_s"]),
                ("decode every image once (1 thread)", decode, fig["decode_only_mb_per_s"]),
                ("ingest stage (decode + validate + HDF5)", ingest, fig["ingest_mb_per_s"])]
        print(f"\nsequence {name}: {total_mb:.1f} MB, {len(images)} images (median of {args.repeats})")
        print(f"{'what':42s} {'s':>8s} {'MB/s':>8s}")
        for what, s, mbps in rows:
            print(f"{what:42s} {s:8.3f} {mbps:8.1f}")
        print(f"ingest / decode-only rate: {fig['ingest_vs_decode_ratio']:.2f} (target >= 0.7)")

        if not args.no_flows:
            f = bench_flows(session_dir, tmp)
            ratio = (f["cold"] - f["empty"]) / max(f["cached"] - f["empty"], 1e-3)
            fig.update({"flow_empty_s": round(f["empty"], 2), "flow_cold_s": round(f["cold"], 2),
                        "flow_cached_s": round(f["cached"], 2), "cold_vs_cached_beyond_empty_ratio": round(ratio, 1),
                        "flow_stages": f["stages"], "flow_sequences": len(session.sequences)})
            print(f"\nprocess_session on {len(session.sequences)} sequences, stages {', '.join(f['stages'])}")
            print(f"{'empty flow (Prefect + cluster start-up)':42s} {f['empty']:8.2f} s")
            print(f"{'cold run':42s} {f['cold']:8.2f} s")
            print(f"{'fully cached re-run (median of 2)':42s} {f['cached']:8.2f} s")
            print(f"(cold - empty) / (cached - empty) = {ratio:.1f} (target >= 20)")
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
