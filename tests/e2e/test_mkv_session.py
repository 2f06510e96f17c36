"""The whole pipeline on an MKV session: the tiny simulated session written as
k4arecorder MKVs runs every stage (in this process, as tests/stage_chain.py
does) and gets the QA of the frame-folder session of the same seed. The MKVs
carry the colour JPEG bytes unchanged and depth/IR losslessly, so the only
difference is the calibration's round trip through the factory form (~1e-14
px): QA agrees to far better than the noise a JPEG re-encode would add."""

from __future__ import annotations

import math

import pytest

QA_RTOL = 1e-4
"""Relative tolerance on every QA metric (a JPEG re-encode moves them by ~1e-2)."""


def _is_timing(key: str) -> bool:
    return "seconds" in key or key.endswith("_s") or "per_s" in key


@pytest.mark.slow
def test_mkv_session_runs_end_to_end_with_the_same_qa(sim_session_dir, tmp_path_factory):
    from stage_chain import processed_tiny

    from egopressure.synth.config import sim_preset
    from egopressure.synth.session import simulate_session

    mkv_dir = tmp_path_factory.mktemp("sim-mkv") / "session"
    simulate_session(mkv_dir, sim_preset("tiny"), layout="mkv")
    assert not any(p.is_dir() and p.name.startswith("cam-") for p in mkv_dir.rglob("*"))
    frames = processed_tiny(sim_session_dir, tmp_path_factory)
    mkv = processed_tiny(mkv_dir, tmp_path_factory)
    assert set(mkv.results) == set(frames.results)
    compared = identical = 0
    worst = 0.0
    for seq, stages in frames.results.items():
        assert set(mkv.results[seq]) == set(stages), seq
        for stage in ("sync", "qa"):
            if stage not in stages:
                continue
            a, b = stages[stage].metrics, mkv.results[seq][stage].metrics
            assert set(a) == set(b), (seq, stage)
            for k, va in a.items():
                vb = b[k]
                if _is_timing(k):
                    continue
                if isinstance(va, float) and math.isnan(va):
                    assert math.isnan(vb), (seq, stage, k)
                    continue
                assert vb == pytest.approx(va, rel=QA_RTOL, abs=1e-9), (seq, stage, k, va, vb)
                compared += stage == "qa"
                identical += stage == "qa" and vb == va
                worst = max(worst, abs(vb - va) / max(abs(va), 1e-12))
    assert compared >= 5, "no QA metrics compared"
    print(f"\n{identical} of {compared} QA metrics identical; largest relative difference {worst:.1e}")
