"""benchmarks/ablation.py end to end on the tiny simulated session, on the real
sync and init stages (its default `--init real`), at a minimal budget (quick
fitting schedules, init without its articulated depth fit and GrabCut, three
variants: two of the pose stage, one of the shape stage). Slow: about a
minute on one thread."""

from __future__ import annotations

import json
import math

import pytest

from benchmark_scripts import load_benchmark

VARIANTS = ("full", "no_depth", "no_arap")
FIGURES = ("tips_vs_clicks_mm", "tips_vs_clicks_median_mm", "tips_vs_gt_mm", "mpjpe_mm", "L_D", "L_M", "wall_s")


@pytest.mark.slow
def test_ablation_runs_on_the_real_init_and_reports_every_variant(sim_session_dir, tmp_path, capsys):
    out = load_benchmark("ablation").main([
        "--session", str(sim_session_dir), "--quick", "--variants", ",".join(VARIANTS), "--threads", "1",
        "--keep", str(tmp_path / "work"), "--set", "init.depth_articulated=false", "--set", "init.mask_refine=none",
        "--set", "init.fit_iterations=20"])
    printed = capsys.readouterr().out
    assert json.loads(printed.strip().splitlines()[-1]) == json.loads(json.dumps(out))
    assert out["variant_init"] == "real"  # the default
    assert "init = real sync + init stages" in printed and "STAND-IN" not in printed
    assert "init (real)" in printed  # the init row's label
    # the real stages ran into the work store (no stand-in's ground-truth sync or init)
    assert out["upstream_s"] > 0 and out["calibration_s"] > 0
    assert set(out["variants"]) == set(VARIANTS)
    for v, figs in out["variants"].items():
        assert set(figs) == set(FIGURES), v
        assert all(math.isfinite(figs[k]) and figs[k] >= 0 for k in FIGURES), (v, figs)
        assert 0 < figs["L_M"] < 1 and 0 < figs["L_D"] < 1, (v, figs)
    assert out["tips_kept"] > 0
    full, init = out["variants"]["full"], out["init"]
    # the fit improves on the real init (directions only: the session is tiny and the budget minimal)
    assert full["L_M"] < init["L_M"] and full["tips_vs_gt_mm"] < init["tips_vs_gt_mm"]
    # a shape-only variant reuses the full objective's pose: the LBS keypoints (tips, MPJPE) are the same
    assert out["variants"]["no_arap"]["tips_vs_gt_mm"] == full["tips_vs_gt_mm"]
    assert out["variants"]["no_arap"]["mpjpe_mm"] == full["mpjpe_mm"]
    # a pose variant fits anew
    assert out["variants"]["no_depth"]["mpjpe_mm"] != full["mpjpe_mm"]


def test_an_unknown_variant_is_an_error_naming_it():
    with pytest.raises(SystemExit, match="unknown variant 'no_such_term'"):
        load_benchmark("ablation").variant_configs("no_such_term", None, None)
