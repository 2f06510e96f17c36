"""Ingest throughput, frame folders and k4arecorder MKVs, and cached re-run speed.

On one simulated sequence, written in both raw layouts from the same seed
(the same frames), in one run:

- frame folders: plain file copy of the sequence folder (the I/O ceiling);
  decoding every image file once with OpenCV (the unavoidable work of a
  validating ingest); the ingest stage (decode + validate + HDF5 write);
- MKVs: plain file copy; decoding every MJPG frame once with PyAV (the
  baseline of the target; depth and IR are raw and need no decoding); the
  ingest stage; and the ingest stage storing depth/IR uncompressed
  (`ingest.compression=none`), to show what the default lzf filter costs.

Like with like: every decode baseline and every ingest run on the same number
of threads (`--threads`, default 1; the ingest's `workers`), and every rate
of a layout is that layout's image bytes (JPEG + PNG files; MJPG + depth + IR
blocks of the MKVs) over the time taken. Each figure is the median of
`--repeats` runs. Then on the whole frame-folder session: `process_session`
cold, fully cached, and an empty flow on the same task runner (Prefect +
cluster start-up) as the baseline of the re-run ratio.

    .venv/bin/python benchmarks/ingest.py [--repeats 3] [--frames 60] [--threads 1] [--no-flows]
        [--color-scale 0.25] [--depth-scale 0.5]

The simulator's default scales give colour 640 x 360 and depth 320 x 288: 2.5
colour pixels per depth pixel, where the real rig (1440P MJPG, NFOV unbinned
depth) has 10; `--color-scale 0.5 --depth-scale 0.5` has the rig's proportion.
With `--no-flows` only one gesture sequence is simulated.

Targets: MKV ingest >= 0.7 x the MJPG decode rate; (cold - empty) /
(cached - empty) >= 20. The last line printed is one JSON object of the
figures (units in the key names).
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
from concurrent.futures import ThreadPoolExecutor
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


def _pool_map(threads: int, fn, items) -> list:
    if threads <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(fn, items))


def bench_copy(files: list[Path], src: Path, tmp: Path) -> float:
    dst = tmp / f"copy-{time.perf_counter_ns()}"
    t = time.perf_counter()
    for f in files:
        out = dst / f.relative_to(src)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f, out)
    dt = time.perf_counter() - t
    shutil.rmtree(dst)
    return dt


def bench_decode_files(files: list[Path], threads: int) -> float:
    """Every image file decoded once with OpenCV."""
    def decode(f: Path) -> None:
        assert cv2.imdecode(np.fromfile(f, np.uint8), cv2.IMREAD_UNCHANGED) is not None

    t = time.perf_counter()
    _pool_map(threads, decode, files)
    return time.perf_counter() - t


def bench_decode_mjpg(mkvs: list[Path], threads: int) -> float:
    """Every MJPG frame of the MKVs decoded once with PyAV (one decoder per
    file, `thread_count` 1; files spread over `threads`)."""
    import av

    def decode(path: Path) -> int:
        n = 0
        with av.open(str(path)) as c:
            s = next(s for s in c.streams.video if s.metadata.get("title") == "COLOR")
            s.codec_context.thread_count = 1
            for pkt in c.demux(s):
                for _ in s.codec_context.decode(pkt):
                    n += 1
        return n

    t = time.perf_counter()
    assert sum(_pool_map(threads, decode, mkvs)) > 0
    return time.perf_counter() - t


def mkv_image_bytes(mkvs: list[Path]) -> int:
    """MJPG + depth + IR block bytes of the MKVs."""
    import av

    total = 0
    for path in mkvs:
        with av.open(str(path)) as c:
            streams = [s for s in c.streams.video if s.metadata.get("title") in ("COLOR", "DEPTH", "IR")]
            total += sum(p.size for p in c.demux(streams) if p.size)
    return total


def bench_ingest(session, name: str, tmp: Path, threads: int, **cfg) -> float:
    """The ingest stage given its upstream ref (the sequence's content hash,
    which keys the stage, is computed first: the flow does it for every run,
    cached or not)."""
    from egopressure.io.ingest import IngestConfig
    from egopressure.io.store import Workspace
    from egopressure.stages.ingest import raw_ref, run_ingest

    ws = Workspace(tmp / f"ws-{time.perf_counter_ns()}")
    ref = raw_ref(session, name)
    t = time.perf_counter()
    res = run_ingest(ws.sequence(f"{session.session_id}/{name}"), ref, IngestConfig(workers=threads, **cfg), session)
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


def _median(fn, repeats: int) -> float:
    return statistics.median(fn() for _ in range(repeats))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=60, help="frames per simulated sequence")
    ap.add_argument("--threads", type=int, default=1, help="threads of every decode baseline and ingest run")
    ap.add_argument("--no-flows", action="store_true", help="skip the process_session timings")
    ap.add_argument("--color-scale", type=float, default=None, help="simulator colour scale (demo: 0.25)")
    ap.add_argument("--depth-scale", type=float, default=None, help="simulator depth scale (demo: 0.5)")
    args = ap.parse_args()

    from egopressure.io.raw import read_raw_session
    from egopressure.synth.config import sim_preset
    from egopressure.synth.session import simulate_session

    n, th = args.repeats, args.threads
    with tempfile.TemporaryDirectory(prefix="bench-ingest-") as d:
        tmp = Path(d)
        over = {k: v for k, v in (("color_scale", args.color_scale), ("depth_scale", args.depth_scale)) if v}
        if args.no_flows:  # one sequence is all the ingest rows need
            over.update(calibration=False, gestures=("index_press_high",))
        cfg = sim_preset("demo", frames_per_sequence=args.frames, **over)
        print(f"simulating a session in both layouts ({args.frames} frames per sequence) ...", flush=True)
        dirs = {layout: simulate_session(tmp / f"session-{layout}", cfg, layout=layout) for layout in ("frames", "mkv")}
        sessions = {layout: read_raw_session(p) for layout, p in dirs.items()}
        name = next(n for n, s in sessions["frames"].sequences.items() if not s.meta.is_calibration)
        fseq, mseq = sessions["frames"].sequences[name], sessions["mkv"].sequences[name]
        images = [p for p in fseq.files() if p.suffix in (".jpg", ".png")]
        mkvs = [r.path for r in mseq.recordings.values()]
        f_mb, m_mb = _size(images) / 1e6, mkv_image_bytes(mkvs) / 1e6

        rows = [
            ("frames", "file copy (I/O ceiling)", _median(lambda: bench_copy(images, fseq.dir, tmp), n), f_mb),
            ("frames", f"decode every image once, OpenCV ({th} thr)", _median(lambda: bench_decode_files(images, th), n), f_mb),
            ("frames", f"ingest stage ({th} thr, lzf)", _median(lambda: bench_ingest(sessions["frames"], name, tmp, th), n), f_mb),
            ("mkv", "file copy (I/O ceiling)", _median(lambda: bench_copy(mkvs, mseq.dir, tmp), n), m_mb),
            ("mkv", f"decode every MJPG frame once, PyAV ({th} thr)", _median(lambda: bench_decode_mjpg(mkvs, th), n), m_mb),
            ("mkv", f"ingest stage ({th} thr, lzf)", _median(lambda: bench_ingest(sessions["mkv"], name, tmp, th), n), m_mb),
            ("mkv", f"ingest stage ({th} thr, no compression)",
             _median(lambda: bench_ingest(sessions["mkv"], name, tmp, th, compression="none"), n), m_mb),
        ]
        s = {(layout, i): sec for i, (layout, _, sec, _) in enumerate(rows)}
        fig = {
            "threads": th, "repeats": n, "cpu_count": os.cpu_count(), "sequence": name,
            "color_scale": cfg.color_scale, "depth_scale": cfg.depth_scale,
            "frames_image_mb": round(f_mb, 2), "frames_images": len(images),
            "frames_copy_mb_per_s": round(f_mb / s["frames", 0], 1),
            "frames_decode_mb_per_s": round(f_mb / s["frames", 1], 1),
            "frames_ingest_mb_per_s": round(f_mb / s["frames", 2], 1),
            "frames_ingest_vs_decode_ratio": round(s["frames", 1] / s["frames", 2], 2),
            "mkv_image_mb": round(m_mb, 2), "mkv_files": len(mkvs),
            "mkv_copy_mb_per_s": round(m_mb / s["mkv", 3], 1),
            "mkv_decode_mjpg_mb_per_s": round(m_mb / s["mkv", 4], 1),
            "mkv_ingest_mb_per_s": round(m_mb / s["mkv", 5], 1),
            "mkv_ingest_vs_decode_ratio": round(s["mkv", 4] / s["mkv", 5], 2),
            "mkv_ingest_uncompressed_mb_per_s": round(m_mb / s["mkv", 6], 1),
            "mkv_ingest_uncompressed_vs_decode_ratio": round(s["mkv", 4] / s["mkv", 6], 2),
        }
        print(f"\nsequence {name}: frame folders {f_mb:.1f} MB in {len(images)} image files; "
              f"MKVs {m_mb:.1f} MB of image blocks in {len(mkvs)} files")
        print(f"median of {n} runs; rates are the layout's image MB over the time\n")
        print(f"{'layout':7s} {'what':46s} {'s':>8s} {'MB/s':>8s}")
        for layout, what, sec, mb in rows:
            print(f"{layout:7s} {what:46s} {sec:8.3f} {mb / sec:8.1f}")
        print(f"\nframes: ingest / decode-only rate = {fig['frames_ingest_vs_decode_ratio']:.2f}")
        print(f"mkv:    ingest / MJPG-decode rate = {fig['mkv_ingest_vs_decode_ratio']:.2f} (target >= 0.7); "
              f"uncompressed store: {fig['mkv_ingest_uncompressed_vs_decode_ratio']:.2f}")

        if not args.no_flows:
            f = bench_flows(dirs["frames"], tmp)
            ratio = (f["cold"] - f["empty"]) / max(f["cached"] - f["empty"], 1e-3)
            fig.update({"flow_empty_s": round(f["empty"], 2), "flow_cold_s": round(f["cold"], 2),
                        "flow_cached_s": round(f["cached"], 2), "cold_vs_cached_beyond_empty_ratio": round(ratio, 1),
                        "flow_stages": f["stages"], "flow_sequences": len(sessions["frames"].sequences)})
            print(f"\nprocess_session on {len(sessions['frames'].sequences)} sequences, stages {', '.join(f['stages'])}")
            print(f"{'empty flow (Prefect + cluster start-up)':54s} {f['empty']:8.2f} s")
            print(f"{'cold run':54s} {f['cold']:8.2f} s")
            print(f"{'fully cached re-run (median of 2)':54s} {f['cached']:8.2f} s")
            print(f"(cold - empty) / (cached - empty) = {ratio:.1f} (target >= 20)")
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
