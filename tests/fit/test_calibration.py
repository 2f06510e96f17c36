"""β-calibration (egopressure.fit.calibration): the stage end to end on the
tiny simulated session, its errors, the calibration plan and the per-beta
step scale."""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fit_workspace import (CALIBRATION_CFG, TIPS, canonical_vertices, fit_workspace, groundtruth_hand,  # noqa: E402
                           hand_from_params)

from egopressure.fit.calibration import CalibrationError, betas_step_scale, calibration_plan
from egopressure.io.raw import SequenceMeta  # noqa: E402
from egopressure.stages.calibration import run_calibration


@pytest.fixture(scope="module")
def ws(sim_session_dir, tmp_path_factory):
    return fit_workspace(sim_session_dir, tmp_path_factory.mktemp("fit"))


def _init(seq):
    with h5py.File(seq.init.path, "r") as f:
        return f["betas"][()].astype(np.float64), f["full_pose"][()].astype(np.float64), f["transl"][()]


def test_calibration_layout(ws):
    with h5py.File(ws.calibration.ref.path, "r") as f:
        T = len(f["full_pose"])
        assert f["betas"].shape == (10,)
        assert f["full_pose"].shape == (T, 48) and f["transl"].shape == (T, 3)
        frames = f["frames"][()]
        assert len(frames) == ws.calibration.metrics["frames_fitted"] > 0
        fitted = np.zeros(T, bool)
        fitted[frames] = True
        # The chosen frames are written, the others are NaN.
        assert np.isfinite(f["full_pose"][()][fitted]).all() and np.isfinite(f["transl"][()][fitted]).all()
        assert np.isnan(f["full_pose"][()][~fitted]).all()
        assert np.all(np.diff(frames) >= CALIBRATION_CFG.frame_stride)
        assert np.all(frames % CALIBRATION_CFG.frame_stride == 0)  # the frames init initialized there
        assert f.attrs["participant"] == "p_001" and f.attrs["hand_side"] == "right"
        assert not f.attrs["fallback"]


def test_calibration_beats_init(ws):
    """The poses written for the fitted frames, with the calibrated betas, are
    far closer to the ground truth than init's; so is the calibrated shape."""
    seq = ws.calibration_seq
    J_gt, _, betas_gt = groundtruth_hand(ws.session_dir, seq.name)
    ib, ifp, itr = _init(seq)
    J_init, _ = hand_from_params(ib, ifp, itr)
    with h5py.File(ws.calibration.ref.path, "r") as f:
        betas, fp, tr, frames = f["betas"][()], f["full_pose"][()], f["transl"][()], f["frames"][()]
    J_fit, _ = hand_from_params(betas, fp[frames], tr[frames])
    e_fit = np.linalg.norm(J_fit - J_gt[frames], axis=-1)
    e_init = np.linalg.norm(J_init[frames] - J_gt[frames], axis=-1)
    assert e_fit.mean() < 0.6 * e_init.mean(), (e_fit.mean(), e_init.mean())
    assert e_fit[:, TIPS].mean() < 0.6 * e_init[:, TIPS].mean()
    assert e_fit.mean() < 0.008
    # The shape in the canonical pose: closer to the ground truth than init's median betas.
    v_gt = canonical_vertices(betas_gt)
    start = np.median(ib, axis=0)
    v2v_fit = np.linalg.norm(canonical_vertices(betas) - v_gt, axis=-1).mean()
    v2v_init = np.linalg.norm(canonical_vertices(start) - v_gt, axis=-1).mean()
    assert v2v_fit < 0.8 * v2v_init, (v2v_fit, v2v_init)
    assert np.all(np.abs(betas) <= CALIBRATION_CFG.max_abs_beta)


def test_calibration_cached(ws):
    seq = ws.calibration_seq
    again = run_calibration(seq.store, seq.ingest, seq.sync, seq.init, CALIBRATION_CFG, device="cpu")
    assert again.computed is False
    assert again.key == ws.calibration.key


def test_calibration_rejects_other_sequences(ws):
    seq = ws.gesture_seq
    with pytest.raises(CalibrationError, match=seq.name) as exc:
        run_calibration(seq.store, seq.ingest, seq.sync, seq.init, CALIBRATION_CFG, device="cpu")
    assert "not a β-calibration sequence" in str(exc.value)
    assert not seq.store.stage_path("calibration").exists()


def _meta(name, pid, side, calib):
    return SequenceMeta(name=name, participant={"id": pid}, gesture="calibration_routine" if calib else "press",
                        hand_side=side, is_calibration=calib)


def test_calibration_plan():
    seqs = {m.name: m for m in (_meta("a_cal_r", "p1", "right", True), _meta("a_press_r", "p1", "right", False),
                                _meta("a_press_l", "p1", "left", False), _meta("b_press_r", "p2", "right", False))}
    plan = calibration_plan(seqs)
    assert plan == {"a_cal_r": "a_cal_r", "a_press_r": "a_cal_r", "a_press_l": None, "b_press_r": None}
    seqs["a_cal_r2"] = _meta("a_cal_r2", "p1", "right", True)
    with pytest.raises(CalibrationError, match="two calibration sequences"):
        calibration_plan(seqs)


def test_betas_step_scale():
    from egopressure.hand.synthetic import synthetic_hand

    model = synthetic_hand("right")
    s = betas_step_scale(model)
    assert s.shape == (10,) and np.isclose(s.max(), 1.0) and np.all(s > 0)
    effect = np.linalg.norm(np.asarray(model.shapedirs), axis=1).mean(0)
    assert np.argmax(s) == np.argmax(effect) and np.argmin(s) == np.argmin(effect)
