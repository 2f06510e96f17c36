"""Accuracy of the real path: the shipped init models and the real sync ->
init -> calibration -> pose -> shape chain, against the simulator's ground
truth.

Every other fit and QA test starts from ground-truth masks
(tests/fit/sim_setup.py), and the init tests use random-weight nets: a
regression in the built-in ONNX models, or in a stage between them and the
QA, would pass those. This test runs every stage for real, as plain functions
into a fresh store (benchmarks/annotate.py's `run_once`, its `--init real`),
at the workspace defaults (configs/default.yaml), on one CPU thread, and
bounds what the QA stage measures at the end: the 3D tips error (mm, the 5
fingertip keypoints vs the simulator's, `tips_mm_<stage>`) and the hard mask
loss L_M (unitless, mean over views, `L_M_<stage>`) of init, pose and shape.

The session is the smallest that has both a β-calibration and an annotated
sequence: the first *test*-split session of egopressure/synth/seeds.py (seed
101, right hand, the "tiny" rig preset, 16 trigger pulses a sequence) with
its calibration routine and only its first gesture, index_press_high (6
timeline frames between the markers' switch-on and -off).

Why not tests/stage_chain.py's `processed_tiny` (the same stages, already run
by tests/test_status.py): it runs at the quick preset (4 pose iterations at
24 px), where the pose stage no longer improves on init at all (seed 0,
with the anatomical PCA prior: tips 9.64 -> 10.37 mm, L_M 0.1295 -> 0.1323),
so it cannot show a pose regression.

Bounds: measured once (`MEASURED`), then tips <= 1.5 x measured and
L_M <= measured + 0.05 (`TIPS_FACTOR`, `L_M_MARGIN`), so that simulator and
hand-prior changes that move the figures a little pass, and a broken stage
does not; and the pose stage must bring L_M to at most 0.85 x init's
(measured 0.705 x; `POSE_GAIN`, `accuracy_problems`). It does not lower the tips error at present (13.77 ->
14.92 mm): `test_the_pose_stage_improves_the_tips_error_on_init` records that
as a strict xfail, to be turned into a plain check once it holds.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

MEASURED = {
    "tips_mm_init": 13.77, "tips_mm_pose": 14.92, "tips_mm_shape": 14.92,
    "L_M_init": 0.1380, "L_M_pose": 0.0973, "L_M_shape": 0.0911,
}
"""What the QA stage reported on the session above (6 timeline frames, all annotated; 4 calibration frames
fitted), at the workspace defaults, CPU, one torch thread."""
TIPS_FACTOR = 1.5
"""A tips error bound is this times the measured one."""
L_M_MARGIN = 0.05
"""An L_M bound is the measured one plus this."""
MIN_ANNOTATED_SHARE = 0.75
"""Fewest timeline frames (share) the pose stage must annotate (measured: all 6)."""
IMPROVED_BY_POSE = ("L_M",)
"""The figures the pose stage must lower to at most `POSE_GAIN` x init's."""
POSE_GAIN = 0.85
"""Measured: L_M after pose = 0.705 x init's; with no pose iterations at all
(`pose.render.crop_schedule=[[32,0],[64,0]]`) 0.988 x (0.1380 -> 0.1364: the calibrated β and the
collision handling alone), which a plain "lower than init" would pass."""
GESTURE = "index_press_high"


def bounds() -> dict[str, float]:
    """Upper bound of each QA figure in `MEASURED`."""
    return {k: v * TIPS_FACTOR if k.startswith("tips_mm_") else v + L_M_MARGIN for k, v in MEASURED.items()}


def real_path_metrics(root: Path, overrides: tuple[str, ...] = ()) -> dict[str, dict]:
    """Simulate the session (module docstring) under `root` and run every stage
    of it for real at the default config with `overrides` (`--set` syntax);
    returns stage -> metrics of the annotated sequence (ingest, sync, init,
    pose, shape, qa) and of its "calibration", plus "seconds" (wall, per part)."""
    import torch

    from benchmark_scripts import load_benchmark
    from egopressure.config import load_config
    from egopressure.io.raw import read_raw_session
    from egopressure.synth.config import SimConfig
    from egopressure.synth.seeds import session_config
    from egopressure.synth.session import simulate_session

    t0 = time.perf_counter()
    base = session_config("test", 0, hand_surface="fitter")  # bounds measured on the fitter's own hand
    sim = SimConfig.model_validate({**base.model_dump(), "gestures": (GESTURE,)})
    session = simulate_session(root / "session", sim)
    t1 = time.perf_counter()
    annotate = load_benchmark("annotate")
    target, cal = annotate.pick_sequences(read_raw_session(session), GESTURE)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run = annotate.run_once(session, root / "store", target, cal, "real", load_config(overrides=list(overrides)),
                                "cpu")
    finally:
        torch.set_num_threads(threads)
    m = run["metrics"]
    out = {st: m[target, st] for st in ("ingest", "sync", "init", "pose", "shape", "qa")}
    out["calibration"] = m[cal, "calibration"]
    out["seconds"] = {"simulation": t1 - t0, "stages": time.perf_counter() - t1}
    return out


def accuracy_problems(metrics: dict[str, dict]) -> list[str]:
    """What is wrong with the real path's figures (`real_path_metrics`); []
    when it is as accurate as measured."""
    problems = []
    qa, sync, init, pose = (metrics[k] for k in ("qa", "sync", "init", "pose"))
    frames = int(sync["timeline_frames"])
    # sync: every timeline frame lies within QaConfig.groundtruth_max_dt_us of a simulated pulse
    if int(qa.get("frames_matched", -1)) != frames:
        problems.append(f"{qa.get('frames_matched')} of {frames} timeline frames matched the ground truth")
    if int(init["frames_initialized"]) != int(init["frames"]):
        problems.append(f"init initialized {init['frames_initialized']} of {init['frames']} frames")
    if pose["frames_annotated"] < MIN_ANNOTATED_SHARE * frames:
        problems.append(f"pose annotated {pose['frames_annotated']} of {frames} frames")
    if metrics["calibration"]["frames_fitted"] < 1:
        problems.append("the β-calibration fitted no frame")
    for key, bound in bounds().items():
        v = qa.get(key)
        if v is None or not v <= bound:  # NaN fails too
            problems.append(f"{key} = {v} > {bound:.4f} (measured {MEASURED[key]})")
    for fig in IMPROVED_BY_POSE:
        a, b = qa.get(f"{fig}_init"), qa.get(f"{fig}_pose")
        if a is None or b is None or not b <= POSE_GAIN * a:
            problems.append(f"the pose stage did not bring {fig} to {POSE_GAIN} x init's or less ({a} -> {b})")
    return problems


def figures(metrics: dict[str, dict]) -> dict[str, float]:
    """The `MEASURED` figures of a run (for messages and reports)."""
    return {k: float(metrics["qa"][k]) for k in MEASURED if k in metrics["qa"]}


@pytest.fixture(scope="module")
def real_path(tmp_path_factory):
    return real_path_metrics(tmp_path_factory.mktemp("real-path"))


@pytest.mark.slow
def test_the_real_init_to_fit_chain_reaches_its_measured_accuracy(real_path):
    problems = accuracy_problems(real_path)
    assert not problems, f"{problems}; figures: {figures(real_path)}; seconds: {real_path['seconds']}"


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="the pose stage raises the tips error of the real init on this session "
                                       "(13.77 -> 14.92 mm when measured); make it a check in IMPROVED_BY_POSE once fixed")
def test_the_pose_stage_improves_the_tips_error_on_init(real_path):
    qa = real_path["qa"]
    assert qa["tips_mm_pose"] < qa["tips_mm_init"], figures(real_path)


def _results(**qa) -> dict:
    """Metrics as `accuracy_problems` reads them, at the measured figures updated by `qa`."""
    return {"sync": {"timeline_frames": 6}, "init": {"frames": 6, "frames_initialized": 6},
            "pose": {"frames_annotated": 6}, "calibration": {"frames_fitted": 4},
            "qa": {**MEASURED, "frames_matched": 6, **qa}}


def test_the_checks_pass_the_measurement_and_name_each_regression():
    assert accuracy_problems(_results()) == []
    assert all(bounds()[k] > v for k, v in MEASURED.items())  # margin over the measurement
    far = max(MEASURED["tips_mm_init"], MEASURED["tips_mm_pose"]) * TIPS_FACTOR + 1  # past both bounds
    assert accuracy_problems(_results(tips_mm_init=far + 1, tips_mm_pose=far)) == [
        f"tips_mm_init = {far + 1} > {bounds()['tips_mm_init']:.4f} (measured {MEASURED['tips_mm_init']})",
        f"tips_mm_pose = {far} > {bounds()['tips_mm_pose']:.4f} (measured {MEASURED['tips_mm_pose']})"]
    stalled = 0.99 * MEASURED["L_M_init"]  # what a pose stage without iterations gave
    assert accuracy_problems(_results(L_M_pose=stalled)) == [
        f"the pose stage did not bring L_M to {POSE_GAIN} x init's or less ({MEASURED['L_M_init']} -> {stalled})"]
    assert accuracy_problems(_results(L_M_shape=float("nan"))) == [
        f"L_M_shape = nan > {bounds()['L_M_shape']:.4f} (measured {MEASURED['L_M_shape']})"]
    assert accuracy_problems(_results(frames_matched=5)) == ["5 of 6 timeline frames matched the ground truth"]
