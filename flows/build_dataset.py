"""`build_dataset`: a hand-pressure dataset annotated by the platform itself.

The chain a lab runs, on simulated captures:

1. simulate one capture session per seed (`egopressure.synth`, the "tiny" rig
   preset: `participants` x `hands` x `gestures`, each participant and hand
   recording the calibration routine first, so the pipeline's β-calibration
   runs), cached on the simulator config under
   `workdir/sim-<key>/session` (`egopressure.synth.gt_store.simulated_session`;
   the ground truth beside it in `session.groundtruth/`, which no stage but
   the QA's error-vs-ground-truth figures reads);
2. `flows.process_session` on each session: ingest, sync, tracking, init,
   calibration, pose, shape, qa, export stages on the Dask task runner the
   pipeline config's runtime section chooses; its stage cache makes a rerun
   compute nothing;
3. `flows.export.export_release` of the annotated (gesture) sequences: a
   release root per session under `<workspace>/release/<session>/`.

Training then reads the workspace's store (`egopressure.learn.datasets.
annotated_sequences(workspace)`) or the release imported into another
workspace (`flows.export.import_release`): the input a lab's training run has.
The sequences' `shape` stages are the pipeline's (`egopressure.stages.shape`),
never `egopressure.synth.gt_store.GT_SHAPE_STAGE`.

Seeds: `seeds` lists the simulator seeds, one session (`dataset-s<seed>`)
each; the default, `DEFAULT_SEEDS`, is a seed no benchmark or test tunes on.
Sessions of different seeds reuse the participant ids p_001, p_002, ...:
a participant split keeps an id's sequences of every seed on one side.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task

from egopressure.config import load_config

DEFAULT_SEEDS: tuple[int, ...] = (101,)
"""Simulator seed of the default dataset: no benchmark, test or tuning run uses it."""
DEFAULT_GESTURES: tuple[str, ...] = ("index_press_high", "press_palm_low")
"""Two gesture families: a fingertip press and a whole-palm press."""


def dataset_sim_configs(participants: int, gestures: tuple[str, ...], frames: int, seeds: tuple[int, ...],
                        hands: tuple[str, ...] = ("right", "left"), calibration_frames: int | None = None,
                        workers: int = 2) -> list:
    """The simulator configs of the dataset, one per seed (with the calibration routine)."""
    from egopressure.synth.gt_store import benchmark_sim_config

    if not seeds:
        raise ValueError("build_dataset: seeds: at least one simulator seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"build_dataset: seeds: repeated seed in {list(seeds)}")
    return [benchmark_sim_config(participants, tuple(gestures), frames, seed=int(s), workers=workers,
                                 calibration=True, hands=tuple(hands), calibration_frames=calibration_frames,
                                 session_id=f"dataset-s{int(s)}") for s in seeds]


@task(name="simulate-session")
def simulate_task(workdir: str, sim_config: dict) -> str:
    """Simulate one session (a no-op when its folder is complete); returns its folder."""
    from egopressure.synth.config import SimConfig
    from egopressure.synth.gt_store import simulated_session

    return str(simulated_session(workdir, SimConfig.model_validate(sim_config)))


@flow(name="build-dataset", log_prints=True)
def build_dataset(workdir: str, participants: int = 2, gestures: list[str] | None = None, frames: int = 24,
                  seeds: list[int] | None = None, hands: list[str] | None = None,
                  calibration_frames: int | None = None, preset: str | None = None,
                  overrides: list[str] | None = None, workspace: str | None = None,
                  export: bool = True) -> dict[str, Any]:
    """Simulate, annotate with the pipeline and export (see the module docstring).

    Args:
        workdir: cache folder of the simulated sessions (`sim-<key>/`).
        participants, gestures, frames, hands, calibration_frames: the capture
            (`frames`: trigger pulses per gesture sequence, 30 Hz).
        seeds: simulator seeds, one session each (None: `DEFAULT_SEEDS`).
        preset, overrides: the pipeline config (`egopressure.config.load_config`:
            a preset of configs/presets/ and `section.key=value` overrides).
        workspace: where the stores go (None: `workdir/workspace`).
        export: export the release after processing.

    Returns {"workspace", "sessions" (session folders), "sequences" (ids
    `<session>/<sequence>` with a shape stage), "release" (session -> release
    root), "shape_keys" (id -> shape stage key), "qa" (id -> the QA stage's
    metrics: losses by stages, errors vs the simulator's ground truth), "ran"
    (stage tasks that computed)}.
    """
    from egopressure.io.store import Workspace, sequence_id
    from flows.export import run_export_release
    from flows.process_session import run_process_session

    logger = get_run_logger()
    cfg = load_config(overrides=list(overrides or []), preset=preset)
    sims = dataset_sim_configs(participants, tuple(gestures or DEFAULT_GESTURES), frames,
                               tuple(seeds if seeds is not None else DEFAULT_SEEDS), tuple(hands or ("right", "left")),
                               calibration_frames)
    ws = Workspace(workspace or Path(workdir) / "workspace")
    sessions = [simulate_task(str(workdir), s.model_dump(mode="json")) for s in sims]
    ids, qa, ran = [], {}, 0
    for sim, session in zip(sims, sessions):
        rows = run_process_session(session, ws.root, cfg)
        ran += sum(r["status"] == "ran" for r in rows)
        for r in rows:
            sid = sequence_id(sim.session_id, r["sequence"])
            if r["stage"] == "shape":
                ids.append(sid)
            elif r["stage"] == "qa":
                qa[sid] = dict(r["metrics"])
    ids = sorted(ids)
    release: dict[str, str] = {}
    if export:
        rt = cfg.runtime.model_dump(mode="json")
        rows = run_export_release(str(ws.root), ids, {"export": cfg.export.model_dump(mode="json"), "runtime": rt})
        ran += sum(bool(r["computed"]) for r in rows)
        for r in rows:
            release[r["sequence"].split("/", 1)[0]] = r["summary"].get("release_root", "")
    keys = {i: ws.sequence(i).info("shape").key for i in ids}
    logger.info(f"build-dataset: {len(ids)} annotated sequences in {ws.root}; {ran} task(s) computed")
    return {"workspace": str(ws.root), "sessions": [str(s) for s in sessions], "sequences": ids,
            "release": release, "shape_keys": keys, "qa": qa, "ran": ran}


def run_build_dataset(workdir: str | Path, **kwargs: Any) -> dict[str, Any]:
    """Call the flow (CLI and benchmark entry point)."""
    return build_dataset(str(Path(workdir).resolve()), **kwargs)
