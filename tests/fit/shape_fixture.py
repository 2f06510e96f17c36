"""A small annotated workspace for the shape-refinement and QA tests: the tiny
simulated session's gesture sequence through ingest, the sync / init
stand-ins (`sim_setup`), pose (short schedule, init betas), shape (short
schedule) and QA (with the simulator's ground truth). Built once per test
process and shared by tests/fit and tests/qa."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # sim_setup (the importlib import mode adds no path)

from egopressure.fit.config import PoseConfig, RenderObjectiveConfig, ShapeConfig  # noqa: E402
from egopressure.stages.contract import StageRef  # noqa: E402

POSE_CFG = PoseConfig(render=RenderObjectiveConfig(crop_schedule=((32, 8),)), betas_fallback="init",
                      first_batch_iterations_factor=1.0)
INIT_NOISE = (1.0, 2.0, 0.02, 0.02, 2.0, 0.2)
"""A milder init than `sim_setup`'s default (orientation bias / per-frame deg, PCA bias / per-frame, root mm,
betas sigma), so that the short pose schedule lands near the pad: these tests are about the shape stage."""
SHAPE_CFG = ShapeConfig(render=RenderObjectiveConfig(crop_schedule=((32, 8),)), pressure_iterations=10)


@dataclass
class AnnotatedWorkspace:
    root: Path
    session_dir: Path
    seq: object  # sim_setup.SimSequence
    pose: StageRef
    shape: StageRef
    qa: StageRef
    groundtruth: object


_CACHE: dict[str, AnnotatedWorkspace] = {}


def annotated_workspace(session_dir: Path, root: Path) -> AnnotatedWorkspace:
    key = str(root)
    if key in _CACHE:
        return _CACHE[key]
    import torch

    torch.set_num_threads(1)
    from sim_setup import InitNoise, prepare_session

    from egopressure.qa.config import QaConfig
    from egopressure.stages.pose import run_pose
    from egopressure.stages.qa import groundtruth_for, run_qa
    from egopressure.stages.shape import run_shape
    from egopressure.synth.groundtruth import groundtruth_dir

    names = [p.stem for p in groundtruth_dir(session_dir).glob("*.h5")]
    gesture = [n for n in names if "calibration" not in n][0]
    seq = prepare_session(session_dir, root / "store", InitNoise(*INIT_NOISE), sequences=[gesture])[gesture]
    pose = run_pose(seq.store, seq.ingest, seq.sync, seq.init, None, POSE_CFG).ref
    shape = run_shape(seq.store, seq.ingest, seq.sync, seq.init, pose, SHAPE_CFG).ref
    gt = groundtruth_for(session_dir=session_dir, sequence=gesture)
    qa = run_qa(seq.store, seq.ingest, seq.sync, seq.init, pose, shape, QaConfig(), groundtruth=gt).ref
    ws = AnnotatedWorkspace(root, Path(session_dir), seq, pose, shape, qa, gt)
    _CACHE[key] = ws
    return ws
