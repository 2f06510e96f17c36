"""Annotation fidelity on a seed split: the paper's tables from the whole
pipeline, measured on sessions the defaults were not tuned on.

    .venv/bin/python benchmarks/fidelity.py --split test|dev [--sessions N] [--frames F]
        [--gestures K] [--preset quick] [--set section.key=value ...] [--work DIR] [--threads 1]

Protocol (`egopressure.synth.seeds`): tune on the dev split (the demo
session is a dev session), report on the test split. For each of the split's
first N sessions (`split_sessions`: the "tiny" rig preset, one participant
and hand, the calibration routine then two gestures; over all six sessions
every gesture family, both hands and every pad texture; `--gestures K`
keeps each session's first K gestures, for smoke runs):

1. simulate it, cached under `--work/sim-<key>/session` (key: the simulator
   config's content hash, `workers` left out; a complete session is reused);
2. run the whole pipeline on it, `flows.process_session.run_process_session`
   (ingest, real sync, tracking, init, β-calibration, pose, shape, QA,
   export) into `--work/workspace`, with the default config, or `--preset` /
   `--set` as the CLI takes them; `runtime.torch_threads` is `--threads`
   unless a `--set` says otherwise. The stage cache makes a rerun compute
   nothing;
3. simulate nail-tip clicks of every annotated sequence from its ground truth
   (`egopressure.qa.clicks.simulate_clicks`, 1.5 px noise, misses and
   outliers; seeded by the session's seed) and triangulate them
   (`egopressure.qa.manual.evaluate_against_clicks`).

Figures (`fidelity_figures`, a pure function of the per-sequence records;
each one a value per session, the mean over its sequences, then the median
and min–max over the sessions):

- "Losses by stages": hard L_M and L_D (1 - IoU, dimensionless) of init,
  pose and shape, overall / with contact / without contact (the QA stage's
  `summary["table"]`);
- 3D tips error, mm, per gesture family and over all: against the simulator's
  fingertips (the QA stage's `tips_mm_<stage>`) and against the tips
  triangulated from the simulated clicks (init, pose, shape);
- pressure reprojection: the QA stage's `pressure_mae_kpa`,
  `pressure_contact_iou`, `pressure_volumetric_iou`, `pressure_correlation`.

Prints the tables, then as the last line one JSON object: split, seeds,
sessions, sequences, preset, overrides, frames, wall_s and the figures
(`<metric>[_<stage>]_<stat>[_<row or family>]`, units in the names).

The simulated hand is the seed split's "fine" one (`--hand-surface fitter`,
the fitter's own model, is a named variant without the model mismatch, so
labelled in the output); the sessions carry the simulator's default
calibration and clock errors. A last table checks issue 20's targets (tips
vs clicks median <= 5.68 mm, aim 4; no family above 8 mm; L_M <= 0.0558 and
L_D <= 0.1317 after shape; each falling at every stage) and says MISSED
where one is; the JSON lists them under "targets_missed".

Measured 2026-12-24 at 1e88806 (the default config, all six test sessions,
16 frames a sequence, runtime.torch_threads=1, the 2-core machine otherwise
idle; 549 s for the six pipeline runs, 465 s for the fitter variant):

    .venv/bin/python benchmarks/fidelity.py --split test --work /work/fid

| after shape, median [min–max] over 6 sessions | fine hand | fitter's hand (variant) |
|---|---|---|
| L_M overall | 0.122 [0.101–0.149] | 0.115 [0.092–0.187] |
| L_D overall | 0.183 [0.118–0.254] | 0.168 [0.108–0.295] |
| tips vs clicks, mm (init -> pose) | 25.5 -> 21.1 [12.8–30.7] | 25.8 -> 18.1 [12.8–31.1] |
| tips vs the simulator's nail tips, mm | 17.3 [11.4–27.0] | 16.4 [9.6–27.6] |
| worst family (tips vs clicks) | grasp edge 29.7 | grasp edge 32.4 |
| pressure contact IoU | 0.945 [0.594–0.975] | 0.929 [0.820–0.990] |

Every accuracy target is missed; every figure falls from stage to stage. The
shape stage moves only the surface (per-vertex displacement), so its
keypoint tips equal the pose stage's. README.md says why the figures are
where they are.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")

STAGES = ("init", "pose", "shape")
"""The meshes compared (the paper's Initial / Pose. / Pose. + Shape.)."""
LOSS_ROWS = ("overall", "with_contact", "without_contact")
PRESSURE_METRICS = ("pressure_mae_kpa", "pressure_contact_iou", "pressure_volumetric_iou", "pressure_correlation")
"""The QA stage's pressure reprojection metrics (mean over a sequence's annotated frames)."""
CLICK_NOISE_PX = 1.5
"""Gaussian noise of the simulated clicks, pixels per axis (`simulate_clicks`' default)."""


def slug(name: str) -> str:
    """A gesture family as a JSON key part: "press palm-and-fingers" -> "press_palm_and_fingers"."""
    return "".join(c if c.isalnum() else "_" for c in name.lower()).strip("_")


# -- the tables, from per-sequence records (pure) -------------------------------------------------


def _spread(values: Iterable[float | None]) -> dict | None:
    """Median, min, max and count of the finite values; None if there are none."""
    v = [float(x) for x in values if x is not None and x == x]
    if not v:
        return None
    return {"median": statistics.median(v), "min": min(v), "max": max(v), "n": len(v)}


def _session_means(records: Sequence[Mapping], value, select=lambda r: True) -> list[float]:
    """Per session (in order of first appearance): the mean of `value(record)`
    over its selected records with a value; sessions without one are left out."""
    by: dict[str, list[float]] = {}
    for r in records:
        if not select(r):
            continue
        x = value(r)
        if x is not None and x == x:
            by.setdefault(r["session"], []).append(float(x))
    return [sum(v) / len(v) for v in by.values()]


def _loss(r: Mapping, metric: str, row: str, stage: str) -> float | None:
    return ((r.get("table") or {}).get(metric) or {}).get(row, {}).get(stage)


def fidelity_figures(records: Sequence[Mapping]) -> dict:
    """The benchmark's figures from per-sequence records.

    A record (one annotated sequence): "session", "family" (gesture family),
    "qa" (the QA stage's metrics: `tips_mm_<stage>`, `pressure_*`, ...),
    "table" (the QA stage's `summary["table"]`: {"L_M" / "L_D": {row:
    {stage: value or None}}}) and optionally "clicks" ({stage: mean 3D tips
    error vs the triangulated clicks, mm, or None}).

    Returns {"losses": {metric: {row: {stage: spread}}}, "tips": {source:
    {family or "all": {stage: spread}}}, "pressure": {metric: spread},
    "sessions": n}, where a spread is {"median", "min", "max", "n"} over the
    sessions' values (each the mean over the session's records) or None where
    no session has a value; source "groundtruth" (the QA's tips_mm) or
    "clicks"."""
    if not records:
        raise ValueError("fidelity_figures: no records (no annotated sequence reached the QA stage)")
    for i, r in enumerate(records):
        for k in ("session", "family", "qa"):
            if k not in r:
                raise ValueError(f"fidelity_figures: record {i} has no {k!r} field")
    losses = {m: {row: {s: _spread(_session_means(records, lambda r, m=m, row=row, s=s: _loss(r, m, row, s)))
                        for s in STAGES} for row in LOSS_ROWS} for m in ("L_M", "L_D")}
    families = sorted({r["family"] for r in records})
    sources = {"groundtruth": lambda r, s: r["qa"].get(f"tips_mm_{s}"),
               "clicks": lambda r, s: (r.get("clicks") or {}).get(s)}
    tips: dict = {}
    for src, get in sources.items():
        tips[src] = {}
        for fam in [*families, "all"]:
            sel = (lambda r: True) if fam == "all" else (lambda r, fam=fam: r["family"] == fam)
            tips[src][fam] = {s: _spread(_session_means(records, lambda r, s=s, get=get: get(r, s), sel))
                              for s in STAGES}
    pressure = {m: _spread(_session_means(records, lambda r, m=m: r["qa"].get(m))) for m in PRESSURE_METRICS}
    return {"losses": losses, "tips": tips, "pressure": pressure, "sessions": len({r["session"] for r in records})}


def flat_figures(figs: Mapping) -> dict[str, float]:
    """The figures as one flat mapping with units in the keys:
    `L_M_shape_median_with_contact` (dimensionless), `tips_mm_shape_median_index_press`
    (vs ground truth), `tips_clicks_mm_shape_max_all`, `pressure_mae_kpa_median`;
    each spread also gives `..._n_sessions`."""
    out: dict[str, float] = {}

    def put(prefix: str, suffix: str, sp: dict | None) -> None:
        if sp is None:
            return
        tail = f"_{suffix}" if suffix else ""
        for stat in ("median", "min", "max"):
            out[f"{prefix}_{stat}{tail}"] = round(sp[stat], 6)
        out[f"{prefix}_n_sessions{tail}"] = sp["n"]

    for m, rows in figs["losses"].items():
        for row, stages in rows.items():
            for s, sp in stages.items():
                put(f"{m}_{s}", row, sp)
    for src, fams in figs["tips"].items():
        name = "tips_mm" if src == "groundtruth" else "tips_clicks_mm"
        for fam, stages in fams.items():
            for s, sp in stages.items():
                put(f"{name}_{s}", slug(fam), sp)
    for m, sp in figs["pressure"].items():
        put(m, "", sp)
    return out


def _cell(sp: dict | None, digits: int) -> str:
    if sp is None:
        return "-"
    return f"{sp['median']:.{digits}f} [{sp['min']:.{digits}f}–{sp['max']:.{digits}f}] n={sp['n']}"


def format_tables(figs: Mapping) -> str:
    """The figures as markdown tables: median [min–max] n=sessions per cell."""
    lines = [f"Losses by stages (hard, 1 - IoU; median [min–max] over {figs['sessions']} session(s))", "",
             "| metric | row | init | pose | shape |", "|---|---|---|---|---|"]
    for m, rows in figs["losses"].items():
        for row, stages in rows.items():
            lines.append(f"| {m} | {row} | " + " | ".join(_cell(stages[s], 3) for s in STAGES) + " |")
    titles = {"groundtruth": "3D tips error vs the simulator's fingertips, mm",
              "clicks": f"3D tips error vs tips triangulated from simulated clicks ({CLICK_NOISE_PX} px), mm"}
    for src, fams in figs["tips"].items():
        lines += ["", titles[src], "", "| gesture family | init | pose | shape |", "|---|---|---|---|"]
        for fam, stages in fams.items():
            lines.append(f"| {fam} | " + " | ".join(_cell(stages[s], 2) for s in STAGES) + " |")
    lines += ["", "Pressure reprojection (shape mesh + pressure map vs the measured pad)", "",
              "| metric | median [min–max] |", "|---|---|"]
    for m, sp in figs["pressure"].items():
        lines.append(f"| {m} | {_cell(sp, 3)} |")
    return "\n".join(lines)


TARGETS_MM = {"tips_clicks_median": 5.68, "tips_clicks_aim": 4.0, "family_median": 8.0}
"""Issue 20's tips targets on the test split, mm: the median over sessions of
the tips error vs simulated clicks after shape (the paper's 5.68 mm; aim 4),
and no gesture family's median above 8 mm."""
TARGET_LOSSES = {"L_M": 0.0558, "L_D": 0.1317}
"""The paper's L_M and L_D after shape (real data): the targets of the overall row."""


def target_checks(figs: Mapping) -> list[tuple[str, str, bool | None]]:
    """The targets as (target, measured, met) rows; met None where no figure
    exists. Losses and tips must also fall at every stage (init > pose >= shape
    for the losses; init > pose for the tips, which the shape stage does not
    move)."""
    rows: list[tuple[str, str, bool | None]] = []

    def med(sp):
        return None if sp is None else sp["median"]

    clicks = figs["tips"]["clicks"]
    t = med(clicks["all"]["shape"])
    for name, bound in (("tips vs clicks, median after shape <= 5.68 mm", TARGETS_MM["tips_clicks_median"]),
                        ("aim: tips vs clicks <= 4 mm", TARGETS_MM["tips_clicks_aim"])):
        rows.append((name, "-" if t is None else f"{t:.2f} mm", None if t is None else t <= bound))
    fams = {f: med(st["shape"]) for f, st in clicks.items() if f != "all"}
    worst = max(((v, f) for f, v in fams.items() if v is not None), default=None)
    rows.append(("no family's median tips vs clicks > 8 mm",
                 "-" if worst is None else f"{worst[0]:.2f} mm ({worst[1]})",
                 None if worst is None else worst[0] <= TARGETS_MM["family_median"]))
    for m, bound in TARGET_LOSSES.items():
        v = med(figs["losses"][m]["overall"]["shape"])
        rows.append((f"{m} overall after shape <= {bound}", "-" if v is None else f"{v:.4f}",
                     None if v is None else v <= bound))
        st = [med(figs["losses"][m]["overall"][s]) for s in STAGES]
        ok = None if None in st else st[0] > st[1] >= st[2]
        rows.append((f"{m} falls at every stage", " > ".join("-" if x is None else f"{x:.4f}" for x in st), ok))
    tips = [med(clicks["all"][s]) for s in STAGES]
    rows.append(("tips vs clicks fall from init to pose", " > ".join("-" if x is None else f"{x:.2f}" for x in tips),
                 None if None in tips else tips[0] > tips[1]))
    return rows


def format_targets(rows: list[tuple[str, str, bool | None]]) -> str:
    lines = ["Targets (issue 20, on the test split)", "", "| target | measured | |", "|---|---|---|"]
    for name, measured, met in rows:
        lines.append(f"| {name} | {measured} | {'met' if met else 'MISSED' if met is False else 'no figure'} |")
    return "\n".join(lines)


# -- running the split ------------------------------------------------------------------------------


def simulated(work: Path, sim_cfg) -> Path:
    """The raw session of `sim_cfg`, simulated under `work/sim-<key>/session`
    (ground truth beside it) unless a complete one is there
    (`egopressure.synth.gt_store.simulated_session`, the cache the learning
    benchmarks share)."""
    from egopressure.synth.gt_store import simulated_session

    return simulated_session(work, sim_cfg)


def click_errors(session_dir: Path, store, seed: int) -> dict[str, float | None]:
    """Mean 3D tips error (mm) of init, pose and shape against the tips
    triangulated from the sequence's simulated clicks."""
    from egopressure.qa.clicks import simulate_clicks
    from egopressure.qa.manual import evaluate_against_clicks
    from egopressure.stages.contract import StageRef

    refs = {s: StageRef.of(store, s) for s in ("ingest", "sync", "tracking", "init", "pose", "shape")}
    clicks = simulate_clicks(session_dir, store.sequence, noise_px=CLICK_NOISE_PX, seed=seed, sync=refs["sync"])
    shape = evaluate_against_clicks(refs, clicks)
    pose = evaluate_against_clicks({k: v for k, v in refs.items() if k != "shape"}, clicks)
    return {"init": shape["init"]["mean_mm"], "pose": pose["annotation"]["mean_mm"],
            "shape": shape["annotation"]["mean_mm"]}


def session_records(sim_cfg, session_dir: Path, workspace: Path, rows: list[dict]) -> list[dict]:
    """One record per sequence with a QA row (see `fidelity_figures`)."""
    from egopressure.io.raw import read_raw_session
    from egopressure.io.store import Workspace, sequence_id
    from egopressure.synth.motion import GESTURES

    session = read_raw_session(session_dir)
    ws = Workspace(workspace)
    out = []
    for r in rows:
        if r["stage"] != "qa" or r.get("error"):
            continue
        meta = session.sequences[r["sequence"]].meta
        store = ws.sequence(sequence_id(session.session_id, r["sequence"]))
        out.append({"session": session.session_id, "seed": sim_cfg.seed, "sequence": r["sequence"],
                    "gesture": meta.gesture, "family": GESTURES[meta.gesture].family, "hand": meta.hand_side,
                    "texture": sim_cfg.textures[0], "qa": dict(r["metrics"]),
                    "table": dict(r.get("summary", {}).get("table") or {}),
                    "clicks": click_errors(session_dir, store, sim_cfg.seed)})
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True, choices=["dev", "test"], help="seed split (egopressure.synth.seeds)")
    ap.add_argument("--sessions", type=int, default=None, help="the split's first N sessions (default: all 6)")
    ap.add_argument("--frames", type=int, default=None, help="trigger pulses per sequence (default: tiny's 16)")
    ap.add_argument("--gestures", type=int, default=None,
                    help="record only each session's first K gestures (default: both; 1 for a smoke run)")
    ap.add_argument("--hand-surface", default="fine", choices=["fine", "fitter"],
                    help="the simulated hand: fine (the protocol's; the fitter cannot represent it exactly) or "
                         "fitter (the fitter's own 778-vertex model: a named variant, no model mismatch)")
    ap.add_argument("--preset", default=None, help="pipeline preset of configs/presets/ (e.g. quick)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="pipeline config override, repeatable (--set pose.lr=0.003)")
    ap.add_argument("--work", type=Path, default=REPO / "out" / "fidelity",
                    help="cache folder of the simulated sessions and the workspace")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (runtime.torch_threads)")
    args = ap.parse_args(argv)

    import torch

    from egopressure.config import load_config
    from egopressure.synth.seeds import split_seeds, split_sessions
    from flows.process_session import run_process_session

    seeds = split_seeds(args.split)
    n = len(seeds) if args.sessions is None else args.sessions
    if not 1 <= n <= len(seeds):
        ap.error(f"--sessions: the {args.split} split has 1..{len(seeds)} sessions, got {n}")
    if args.threads < 1:
        ap.error(f"--threads: at least 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    overrides = [f"runtime.torch_threads={args.threads}", *args.overrides]
    cfg = load_config(overrides=overrides, preset=args.preset)  # a bad key: ConfigError naming it
    sims = split_sessions(args.split, args.frames, args.hand_surface)[:n]
    if args.gestures is not None:
        if args.gestures < 1:
            ap.error(f"--gestures: at least 1, got {args.gestures}")
        sims = [s.model_copy(update={"gestures": s.gestures[:args.gestures]}) for s in sims]
    work = args.work.resolve()
    workspace = work / "workspace"
    t0 = time.perf_counter()
    records: list[dict] = []
    for sim in sims:
        session_dir = simulated(work, sim)
        rows = run_process_session(session_dir, workspace, cfg)
        records += session_records(sim, session_dir, workspace, rows)
        print(f"{sim.session_id}: {sum(r['status'] == 'ran' for r in rows)} stage(s) ran, "
              f"{sum(r['status'] == 'cached' for r in rows)} cached", flush=True)
    wall = time.perf_counter() - t0
    figs = fidelity_figures(records)
    print(f"\nfidelity, {args.split} split, seeds {[s.seed for s in sims]}, hand {args.hand_surface}"
          f"{'' if args.hand_surface == 'fine' else ' (VARIANT: the fitter own model, no model mismatch)'}"
          f", preset {args.preset or 'default'}"
          f"{', overrides ' + ' '.join(args.overrides) if args.overrides else ''}, wall {wall:.0f} s\n")
    print(format_tables(figs))
    checks = target_checks(figs)
    print("\n" + format_targets(checks))
    out = {"split": args.split, "seeds": [s.seed for s in sims], "sessions": len(sims),
           "hand_surface": args.hand_surface, "targets_missed": [n for n, _, met in checks if met is False],
           "sequences": [f"{r['session']}/{r['sequence']}" for r in records], "preset": args.preset or "default",
           "overrides": args.overrides, "frames_per_sequence": sims[0].frames_per_sequence, "wall_s": round(wall, 1),
           **flat_figures(figs)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
