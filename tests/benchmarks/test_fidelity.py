"""benchmarks/fidelity.py: the table function on hand-made QA records (medians,
spreads over sessions, per-family grouping, missing values), and one end-to-end
run of the script on its smallest setting (slow: the whole pipeline on one
tiny session: a calibration routine and one index press, 13 frames each, the
quick preset; 137 and 170 s measured at load averages 8-9 on the shared 2-core machine,
2026-12-24, so its wall time is not asserted)."""

from __future__ import annotations

import json
import time

import pytest

from benchmark_scripts import load_benchmark

def _bench():
    return load_benchmark("fidelity")


def _record(session: str, family: str, tips_shape: float, lm_shape_contact: float | None, mae: float,
            clicks_shape: float | None = None) -> dict:
    return {"session": session, "family": family,
            "qa": {"tips_mm_init": 2 * tips_shape, "tips_mm_pose": tips_shape + 1, "tips_mm_shape": tips_shape,
                   "pressure_mae_kpa": mae},
            "table": {"L_M": {"overall": {"init": 0.5, "pose": 0.3, "shape": 0.2},
                              "with_contact": {"init": 0.5, "pose": 0.3, "shape": lm_shape_contact},
                              "without_contact": {"init": 0.5, "pose": 0.3, "shape": 0.2}},
                      "L_D": {"overall": {"init": 0.6, "pose": 0.4, "shape": 0.35}}},
            "clicks": {"init": None, "pose": None, "shape": clicks_shape}}


RECORDS = [
    # session a: two index presses (session value = their mean) and a palm press
    _record("a", "index press", 4.0, 0.10, 1.0, clicks_shape=5.0),
    _record("a", "index press", 6.0, 0.30, 3.0, clicks_shape=7.0),
    _record("a", "press palm", 10.0, None, 2.0),
    _record("b", "index press", 9.0, 0.40, 5.0),
    _record("c", "press palm", 20.0, 0.10, 4.0),
]


def test_figures_are_medians_and_spreads_over_session_means():
    figs = _bench().fidelity_figures(RECORDS)
    assert figs["sessions"] == 3
    ip = figs["tips"]["groundtruth"]["index press"]["shape"]
    assert ip == {"median": 7.0, "min": 5.0, "max": 9.0, "n": 2}  # sessions a (mean of 4, 6) and b
    palm = figs["tips"]["groundtruth"]["press palm"]["shape"]
    assert palm == {"median": 15.0, "min": 10.0, "max": 20.0, "n": 2}
    # "all": per session over all its sequences: a = (4+6+10)/3, b = 9, c = 20
    assert figs["tips"]["groundtruth"]["all"]["shape"]["median"] == pytest.approx(9.0)
    assert figs["tips"]["groundtruth"]["all"]["shape"]["min"] == pytest.approx(20 / 3)
    assert figs["tips"]["groundtruth"]["index press"]["init"]["median"] == 14.0
    # a missing cell (None) is left out of its session's mean: a = (0.1+0.3)/2, b = 0.4, c = 0.1
    lm = figs["losses"]["L_M"]["with_contact"]["shape"]
    assert lm["median"] == pytest.approx(0.2) and lm["n"] == 3 and lm["max"] == pytest.approx(0.4)
    # a row the tables lack gives no figure, not a zero
    assert figs["losses"]["L_D"]["with_contact"]["shape"] is None
    # clicks only where measured: session a's index presses
    assert figs["tips"]["clicks"]["index press"]["shape"] == {"median": 6.0, "min": 6.0, "max": 6.0, "n": 1}
    assert figs["tips"]["clicks"]["press palm"]["shape"] is None
    assert figs["pressure"]["pressure_mae_kpa"] == {"median": 4.0, "min": 2.0, "max": 5.0, "n": 3}
    assert figs["pressure"]["pressure_contact_iou"] is None


def test_flat_figures_and_table_text():
    bench = _bench()
    figs = bench.fidelity_figures(RECORDS)
    flat = bench.flat_figures(figs)
    assert flat["tips_mm_shape_median_index_press"] == 7.0
    assert flat["tips_mm_shape_max_press_palm"] == 20.0
    assert flat["tips_mm_shape_n_sessions_index_press"] == 2
    assert flat["tips_clicks_mm_shape_median_index_press"] == 6.0
    assert "tips_clicks_mm_shape_median_press_palm" not in flat
    assert flat["L_M_shape_median_with_contact"] == pytest.approx(0.2)
    assert flat["pressure_mae_kpa_median"] == 4.0
    assert bench.slug("press palm-and-fingers") == "press_palm_and_fingers"
    text = bench.format_tables(figs)
    assert "| index press | 14.00 [10.00–18.00] n=2 |" in text
    assert "| L_D | overall | 0.600 [0.600–0.600] n=3 | 0.400 [0.400–0.400] n=3 | 0.350 [0.350–0.350] n=3 |" in text
    assert "| L_D | with_contact | - | - | - |" in text


def test_targets_say_which_are_missed():
    bench = _bench()
    checks = {name: (measured, met) for name, measured, met in bench.target_checks(bench.fidelity_figures(RECORDS))}
    # clicks exist only for session a's index presses: 6.0 mm after shape, above 5.68 and above the 4 mm aim
    assert checks["tips vs clicks, median after shape <= 5.68 mm"] == ("6.00 mm", False)
    assert checks["aim: tips vs clicks <= 4 mm"][1] is False
    assert checks["no family's median tips vs clicks > 8 mm"] == ("6.00 mm (index press)", True)
    assert checks["L_M overall after shape <= 0.0558"] == ("0.2000", False)
    assert checks["L_M falls at every stage"] == ("0.5000 > 0.3000 > 0.2000", True)
    assert checks["tips vs clicks fall from init to pose"][1] is None  # no click figures for init and pose
    text = bench.format_targets(bench.target_checks(bench.fidelity_figures(RECORDS)))
    assert "| L_M overall after shape <= 0.0558 | 0.2000 | MISSED |" in text
    assert "| tips vs clicks fall from init to pose | - > - > 6.00 | no figure |" in text


def test_bad_records_are_refused():
    bench = _bench()
    with pytest.raises(ValueError, match="no records"):
        bench.fidelity_figures([])
    with pytest.raises(ValueError, match="record 0 has no 'family'"):
        bench.fidelity_figures([{"session": "a", "qa": {}}])


@pytest.mark.slow
def test_fidelity_benchmark_end_to_end(tmp_path, capsys):
    t0 = time.perf_counter()
    out = _bench().main(["--split", "test", "--sessions", "1", "--frames", "13", "--gestures", "1",
                         "--preset", "quick", "--work", str(tmp_path / "work")])
    seconds = time.perf_counter() - t0
    printed = capsys.readouterr().out
    last = json.loads(printed.strip().splitlines()[-1])
    assert last == json.loads(json.dumps(out))
    assert last["split"] == "test" and last["seeds"] == [101] and last["preset"] == "quick"
    assert last["sequences"] == ["test-s101/p_001_index_press_high_right"]
    assert "Losses by stages" in printed and "| index press |" in printed
    for key in ("L_M_init_median_overall", "L_M_shape_median_overall", "L_D_shape_median_with_contact",
                "tips_mm_shape_median_index_press", "tips_clicks_mm_shape_median_index_press",
                "pressure_mae_kpa_median", "pressure_contact_iou_median"):
        assert key in last, key
    assert last["tips_mm_shape_median_index_press"] > 0
    assert last["L_M_shape_median_overall"] < last["L_M_init_median_overall"]  # the fit improves on init
    assert last["wall_s"] <= seconds + 0.05  # rounded to 0.1 s
