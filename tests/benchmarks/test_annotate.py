"""benchmarks/annotate.py end to end on the tiny simulated session: both
variants run every stage they name and print the table and the JSON line
whose figures the docs quote (slow: the real variant runs init on two
sequences)."""

from __future__ import annotations

import json
import math

import pytest

from benchmark_scripts import load_benchmark

def _bench():
    return load_benchmark("annotate")


@pytest.mark.slow
@pytest.mark.parametrize("init", ["groundtruth", "real"])
def test_annotate_benchmark_prints_its_figures(sim_session_dir, capsys, init):
    out = _bench().main(["--session", str(sim_session_dir), "--init", init, "--threads", "1"])
    printed = capsys.readouterr().out
    assert json.loads(printed.strip().splitlines()[-1]) == json.loads(json.dumps(out))
    assert out["variant_init"] == init
    if init == "groundtruth":
        assert "GROUND-TRUTH STAND-IN" in printed
        assert out["init_s_per_frame_wall"] == 0.0  # the stand-in is not timed as init
    else:
        assert "real sync + init" in printed and out["init_s_per_frame_wall"] > 0
        assert out["init_seconds_depth_articulated_per_frame"] > 0  # init's own phase timers reach the table
    assert out["annotated_frames"] > 0 and out["pose_s_per_frame_wall"] > 0 and out["shape_s_per_frame_wall"] > 0
    assert math.isclose(out["annotation_s_per_frame_wall"], out["init_s_per_frame_wall"] + out["pose_s_per_frame_wall"]
                        + out["shape_s_per_frame_wall"])
    # the fit improves on init (the tiny session is small, so only the direction is checked)
    assert out["qa_L_M_shape"] < out["qa_L_M_init"]
    assert out["qa_tips_mm_pose"] < out["qa_tips_mm_init"]
