"""The build-dataset flow (a simulated capture annotated by the pipeline, then
exported), and the pressure benchmark's rule that a model trained on the
pipeline's annotation is scored on the ground truth's test samples."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from benchmark_scripts import load_benchmark

SEQ = "p_001_index_press_high_right"


@pytest.mark.services
@pytest.mark.slow
def test_build_dataset_annotates_with_the_pipeline_and_caches(prefect_server, tmp_path):
    """The smallest capture (one participant, one hand, one gesture, 16 frames,
    with the calibration routine) through simulation, process_session (quick
    preset) and export: the gesture sequence's `shape` is the pipeline's, the
    β-calibration ran, the release exists; a second call computes nothing."""
    from egopressure.config import load_config
    from egopressure.io.store import Workspace
    from egopressure.stages.registry import STAGES
    from egopressure.synth.gt_store import GT_SHAPE_STAGE, is_groundtruth_shape
    from flows.build_dataset import DEFAULT_SEEDS, build_dataset

    kwargs = dict(participants=1, hands=["right"], gestures=["index_press_high"], frames=16, preset="quick",
                  overrides=["runtime.processes=false", "runtime.torch_threads=1"])
    out = build_dataset(str(tmp_path / "work"), **kwargs)
    session = f"dataset-s{DEFAULT_SEEDS[0]}"
    sid = f"{session}/{SEQ}"
    assert out["sequences"] == [sid]
    assert out["workspace"] == str(tmp_path / "work" / "workspace")
    ws = Workspace(out["workspace"])
    assert set(ws.sequences()) == {sid, f"{session}/p_001_calibration_routine_right"}
    store = ws.sequence(sid)
    info = store.info("shape")
    assert out["shape_keys"] == {sid: info.key}
    assert not is_groundtruth_shape(store.stage_path("shape"))  # no ground-truth label on the stage file
    assert info.code_version != GT_SHAPE_STAGE.code_version()
    quick_shape = load_config(preset="quick").section(STAGES["shape"].section)
    assert info.code_version == STAGES["shape"].definition.code_version(quick_shape)  # the pipeline's shape stage
    assert "pose" in info.upstream and store.has("pose") and store.has("init")
    assert ws.sequence(f"{session}/p_001_calibration_routine_right").has("calibration")  # β-calibration ran
    assert out["qa"][sid]["mpjpe_mm_shape"] > 0  # the QA's error vs the simulator's ground truth
    release = Path(out["release"][session])
    assert release == ws.root / "release" / session and (release / "configs").is_dir()
    assert any((release / "data").rglob("*.parquet"))
    assert Path(out["sessions"][0], "COMPLETE").is_file()
    assert out["ran"] > 0

    ids = {st: store.info(st).write_id for st in store.stages()}
    again = build_dataset(str(tmp_path / "work"), **kwargs)
    assert again["ran"] == 0 and again["shape_keys"] == out["shape_keys"]
    assert {st: store.info(st).write_id for st in store.stages()} == ids


def test_build_dataset_rejects_bad_seeds():
    from flows.build_dataset import dataset_sim_configs

    with pytest.raises(ValueError, match="seeds"):
        dataset_sim_configs(1, ("index_press_high",), 16, ())
    with pytest.raises(ValueError, match="repeated seed"):
        dataset_sim_configs(1, ("index_press_high",), 16, (3, 3))
    cfgs = dataset_sim_configs(2, ("index_press_high",), 16, (3, 4))
    assert [c.session_id for c in cfgs] == ["dataset-s3", "dataset-s4"] and all(c.calibration for c in cfgs)


def _bench():
    return load_benchmark("pressure_tables")


def _perturbed_copy(gt_ws: Path, out: Path, sequence_id: str) -> None:
    """A copy of the ground-truth workspace whose shape stage reads as another
    annotation: no ground-truth label, the hand 20 mm off along x, no UV pressure."""
    shutil.copytree(gt_ws / "store", out / "store")
    from egopressure.io.store import Workspace

    path = Workspace(out).sequence(sequence_id).stage_path("shape")
    with h5py.File(path, "r+") as f:
        del f.attrs["annotation_source"]
        for name in ("vertices", "joint_position"):
            f[name][...] = f[name][()] + np.float32([0.02, 0.0, 0.0])
        f["pressure_map"][...] = 0.0


def test_the_benchmark_scores_other_annotations_on_the_groundtruth(sim_session_dir, tmp_path):
    """`scored_data("pipeline", ...)`: training samples from the other
    annotation, test samples (crops, meshes, UV targets) from the ground truth;
    the ground-truth column is its own test set; mismatched inputs are refused."""
    from egopressure.io.store import Workspace
    from egopressure.learn.datasets import DatasetConfig, SplitConfig, annotated_sequences
    from egopressure.synth.gt_store import annotation_errors, build_groundtruth_workspace, \
        groundtruth_evaluation_data

    gt_ws = sim_session_dir.parent / "gt-workspace"  # shared with the other tests of the tiny session
    build_groundtruth_workspace(sim_session_dir, gt_ws, sequences=[SEQ])
    sid = Workspace(gt_ws).sequence(SEQ).id
    _perturbed_copy(gt_ws, tmp_path / "pipe", sid)
    seqs = {"groundtruth": annotated_sequences(gt_ws, [sid]), "pipeline": annotated_sequences(tmp_path / "pipe", [sid])}
    # one participant: temporal blocks; a test block from 30 % of the frames on holds the presses
    cfg, split = DatasetConfig(crop_size=32), SplitConfig(by="frames", test_share=0.7)
    bench = _bench()
    data = bench.scored_data("pipeline", seqs, cfg, split)
    own = bench.scored_data("groundtruth", seqs, cfg, split)
    assert len(data.test) == len(own.test) > 0 and data.test.samples == own.test.samples
    assert Path(data.test.sequences[0].shape.path).is_relative_to(gt_ws)
    assert Path(data.train.sequences[0].shape.path).is_relative_to(tmp_path / "pipe")
    i = int(np.argmax([float(own.test[k]["uv_pressure"].sum()) for k in range(len(own.test))]))
    a, b = data.test[i], own.test[i]
    assert float(b["uv_pressure"].sum()) > 0  # a contact frame of the test block
    for k in ("uv_pressure", "vertices", "image", "K"):
        assert np.array_equal(a[k].numpy(), b[k].numpy()), k  # the ground truth's labels and crops
    assert data.train.data(0).uv_kpa.max() == 0 < own.train.data(0).uv_kpa.max()  # training reads the other one
    assert data.key != own.key and data.annotation_sources == {SEQ: "pipeline"}

    errs = annotation_errors(seqs["pipeline"], seqs["groundtruth"])
    assert errs["frames"] > 0 and abs(errs["mpjpe_mm"] - 20.0) < 0.01 and abs(errs["v2v_mm"] - 20.0) < 0.01
    assert annotation_errors(seqs["groundtruth"], seqs["groundtruth"])["mpjpe_mm"] == 0.0
    with pytest.raises(ValueError, match="no ground-truth shape stage"):
        groundtruth_evaluation_data(seqs["groundtruth"], seqs["pipeline"], cfg, split)
    with pytest.raises(ValueError, match="sequences differ"):
        groundtruth_evaluation_data(seqs["pipeline"], [], cfg, split)


def test_build_dataset_command_refuses_bad_options_before_running(tmp_path):
    """`egopressure build-dataset`: a bad --seeds list or config key ends with
    exit code 2 and the option named, before anything is simulated."""
    import typer
    from typer.testing import CliRunner

    from deployments.dataset_commands import register

    app = typer.Typer()
    register(app)
    app.command("noop")(lambda: None)  # two commands: typer then dispatches by name
    res = CliRunner().invoke(app, ["build-dataset", str(tmp_path / "w"), "--seeds", "1,x"])
    assert res.exit_code == 2 and "--seeds" in res.output
    res = CliRunner().invoke(app, ["build-dataset", str(tmp_path / "w"), "--set", "pose.no_such_key=1"])
    assert res.exit_code == 2 and "pose.no_such_key" in res.output
    assert not (tmp_path / "w").exists()
