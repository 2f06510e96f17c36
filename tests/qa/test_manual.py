"""Evaluation against manual nail-tip clicks (egopressure.qa.manual), with
the click files and the simulated annotator (egopressure.qa.clicks) and the
triangulation of the clicked tips (egopressure.qa.tip_triangulation)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "fit"))

from egopressure.qa.clicks import (FINGERS, TIP_KEYPOINTS, ClickFileError, ManualClicks, read_clicks,  # noqa: E402
                                   simulate_clicks, write_clicks)
from egopressure.qa.manual import evaluate_against_clicks, pool_evaluations  # noqa: E402
from egopressure.qa.tip_triangulation import triangulate_clicks  # noqa: E402

HEADER = "sequence,frame,camera,finger,u,v,annotator\n"


def _write(tmp_path, text, name="clicks.csv"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# ------------------------------------------------------------------------------------------------ the parser


def test_read_clicks_csv_and_json(tmp_path):
    p = _write(tmp_path, "# comment\n" + HEADER + "s1,3,2,index,10.5,20.25,ab\n\ns1,3,cam-5,Thumb,1,2,\n")
    c = read_clicks(p)
    assert len(c) == 2 and list(c.line) == [3, 5]
    assert c.camera.tolist() == ["2", "5"] and [FINGERS[i] for i in c.finger] == ["index", "thumb"]
    np.testing.assert_allclose(c.uv, [[10.5, 20.25], [1, 2]])
    back = read_clicks(write_clicks(c, tmp_path / "back.csv"))
    np.testing.assert_allclose(back.uv, c.uv)
    assert back.frame.tolist() == [3, 3] and back.annotator.tolist() == ["ab", ""]
    j = tmp_path / "clicks.json"
    j.write_text(json.dumps({"clicks": [{"sequence": "s1", "frame": 0, "camera": "d", "finger": "pinky",
                                         "u": 5, "v": 6}]}))
    cj = read_clicks(j)
    assert cj.camera.tolist() == ["d"] and cj.finger.tolist() == [4]


@pytest.mark.parametrize("body, where, field", [
    ("s1,3,2,index,10,20,a\ns1,x,2,index,10,20,a\n", ":3:", "'frame'"),
    ("s1,3.5,2,index,10,20,a\n", ":2:", "'frame'"),
    ("s1,-1,2,index,10,20,a\n", ":2:", "'frame'"),
    ("s1,3,0,index,10,20,a\n", ":2:", "'camera'"),
    ("s1,3,9,index,10,20,a\n", ":2:", "'camera'"),
    ("s1,3,2,toe,10,20,a\n", ":2:", "'finger'"),
    ("s1,3,2,index,ten,20,a\n", ":2:", "'u'"),
    ("s1,3,2,index,10,nan,a\n", ":2:", "'v'"),
    ("s1,3,2,index,-3,20,a\n", ":2:", "'u'"),
    ("s1,3,2,index,10,,a\n", ":2:", "'v'"),
    ("s1,3,2,index,10,20\n", ":2:", "expected 7 fields"),
    ("s1,3,2,index,10,20,a\ns1,3,2,index,11,21,a\n", ":3:", "duplicate"),
])
def test_read_clicks_errors_name_file_line_and_field(tmp_path, body, where, field):
    p = _write(tmp_path, HEADER + body)
    with pytest.raises(ClickFileError) as e:
        read_clicks(p)
    msg = str(e.value)
    assert msg.startswith(str(p) + where) and field in msg, msg


def test_read_clicks_header_and_json_errors(tmp_path):
    with pytest.raises(ClickFileError, match=r"clicks.csv:1: header: column 'v' is missing"):
        read_clicks(_write(tmp_path, "sequence,frame,camera,finger,u\n"))
    with pytest.raises(ClickFileError, match=r":1: header: unknown column 'w'"):
        read_clicks(_write(tmp_path, "sequence,frame,camera,finger,u,v,w\n"))
    with pytest.raises(ClickFileError, match=r"empty click file"):
        read_clicks(_write(tmp_path, "# nothing\n"))
    j = tmp_path / "c.json"
    j.write_text(json.dumps([{"sequence": "s", "frame": 0, "camera": "1", "finger": "index", "u": 1, "v": 2},
                             {"sequence": "s", "frame": 0, "camera": "1", "finger": "index", "u": 1, "v": 2, "x": 1}]))
    with pytest.raises(ClickFileError, match=r"c.json:2: unknown field 'x'"):
        read_clicks(j)
    # two annotators of one view are fine (averaged when triangulating)
    c = read_clicks(_write(tmp_path, HEADER + "s1,3,2,index,10,20,a\ns1,3,2,index,11,21,b\n"))
    assert len(c) == 2


# ---------------------------------------------------------------------------------------- on a simulated sequence


@pytest.fixture(scope="module")
def sim_seq(sim_session_dir, tmp_path_factory):
    from sim_setup import prepare_session

    from egopressure.io.raw import read_raw_session

    session = read_raw_session(sim_session_dir)
    name = next(n for n, s in session.sequences.items() if not s.meta.is_calibration)
    return prepare_session(sim_session_dir, tmp_path_factory.mktemp("manual_store"), sequences=[name])[name]


@pytest.fixture(scope="module")
def exact_clicks(sim_session_dir, sim_seq):
    return simulate_clicks(sim_session_dir, sim_seq.name, noise_px=0.0, miss_prob=0.0, outlier_prob=0.0)


def _gt_tips(sim_session_dir, name):
    from egopressure.synth import load_groundtruth

    return load_groundtruth(sim_session_dir, name).mesh["keypoints"][:, list(TIP_KEYPOINTS)].astype(np.float64)


def _triangulate(seq, clicks, **kw):
    from egopressure.io.frames import SequenceFrames

    with SequenceFrames(seq.ingest, seq.sync) as frames:
        return triangulate_clicks(clicks, frames, **kw)


def test_simulated_clicks_respect_visibility(sim_session_dir, sim_seq, exact_clicks):
    from egopressure.qa.clicks import tip_visibility

    vis = tip_visibility(sim_session_dir, sim_seq.name)
    assert len(exact_clicks) == int(vis["visible"].sum()) > 20
    assert 0 < vis["visible"].mean() < 0.9  # some tips are hidden (by the hand or out of the mask)
    k, f = exact_clicks.frame, exact_clicks.finger
    j = np.asarray([vis["views"].index(c) for c in exact_clicks.camera])
    assert vis["visible"][k, j, f].all()
    np.testing.assert_allclose(exact_clicks.uv, vis["uv"][k, j, f], atol=1e-9)
    noisy = simulate_clicks(sim_session_dir, sim_seq.name, noise_px=1.5, seed=1, miss_prob=0.2)
    assert 0.6 * len(exact_clicks) < len(noisy) < 0.95 * len(exact_clicks)


def test_exact_clicks_recover_ground_truth_tips(sim_session_dir, sim_seq, exact_clicks):
    tips = _triangulate(sim_seq, exact_clicks)
    gt = _gt_tips(sim_session_dir, sim_seq.name)
    multi = tips.n_clicked >= 2
    assert multi.sum() >= 10
    assert tips.kept[multi].all() and not tips.kept[~multi].any()
    assert set(tips.reason[~multi]) <= {"single view"}
    err_mm = np.linalg.norm(tips.point[multi] - gt[tips.frame[multi], tips.finger[multi]], axis=-1) * 1000
    assert err_mm.max() < 1.0, err_mm.max()
    # the clicks are where the rendering cameras put the tips; the residual left is the session's written
    # calibration error (egopressure.synth.calibration_error, ~0.2 px RMS at the tiny preset's resolution)
    assert np.nanmax(tips.max_residual_px) < 0.6


def test_reprojection_filter_drops_an_outlier_click(sim_session_dir, sim_seq, exact_clicks):
    tips = _triangulate(sim_seq, exact_clicks)
    gt = _gt_tips(sim_session_dir, sim_seq.name)
    c = exact_clicks

    def tip_clicks(n):
        return np.flatnonzero((c.frame == tips.frame[n]) & (c.finger == tips.finger[n]))

    three = int(np.flatnonzero(tips.n_clicked >= 3)[0])
    two = int(np.flatnonzero(tips.n_clicked == 2)[0])
    uv = c.uv.copy()
    uv[tip_clicks(three)[0]] += [6.0, -5.0]  # one bad view of a tip seen 3+ times: rejected, tip kept
    # a 2-view tip with an inconsistent view: dropped. Two views absorb a shift along their epipolar line,
    # so of two orthogonal shifts of 7.8 px take the one that leaves the larger residual with no threshold
    i2 = tip_clicks(two)[0]

    def residual(shift):
        moved = c.uv.copy()
        moved[i2] += shift
        t = _triangulate(sim_seq, ManualClicks(c.sequence, c.frame, c.camera, c.finger, moved, c.annotator, c.line,
                                               c.source), max_reprojection_px=50.0)
        return t.max_residual_px[two]

    uv[i2] += max(([6.0, -5.0], [5.0, 6.0]), key=residual)
    bad = ManualClicks(c.sequence, c.frame, c.camera, c.finger, uv, c.annotator, c.line, c.source)
    t2 = _triangulate(sim_seq, bad)
    assert t2.kept[three] and t2.n_used[three] == tips.n_clicked[three] - 1
    err = np.linalg.norm(t2.point[three] - gt[t2.frame[three], t2.finger[three]]) * 1000
    assert err < 1.0 and t2.max_residual_px[three] < 2.0
    assert not t2.kept[two] and t2.reason[two] == "reprojection"
    # with a looser threshold the outlier view stays and pulls the tip off
    t3 = _triangulate(sim_seq, bad, max_reprojection_px=50.0)
    assert t3.kept[three] and t3.n_used[three] == tips.n_clicked[three]
    assert np.linalg.norm(t3.point[three] - gt[t3.frame[three], t3.finger[three]]) * 1000 > 1.0
    assert (t2.kept != tips.kept).sum() == 1  # only the 2-view tip is lost


def test_clicks_that_do_not_fit_the_sequence_name_their_line(sim_seq, exact_clicks):
    c = exact_clicks.select(np.arange(3))
    late = ManualClicks(c.sequence, c.frame + 1000, c.camera, c.finger, c.uv, c.annotator, c.line, "f.csv")
    with pytest.raises(ClickFileError, match=r"f.csv:1: field 'frame': 10\d\d is outside"):
        _triangulate(sim_seq, late)
    off = ManualClicks(c.sequence, c.frame, c.camera, c.finger, c.uv + [5000.0, 0.0], c.annotator, c.line, "f.csv")
    with pytest.raises(ClickFileError, match=r"f.csv:1: field 'u'.*outside camera"):
        _triangulate(sim_seq, off)


def _write_annotation(path, keypoints, has):
    """A shape-stage-like file (`joint_position`, `has_annotation`) for the evaluation."""
    with h5py.File(path, "w") as f:
        f["joint_position"] = keypoints
        f["has_annotation"] = has


def test_end_to_end_on_simulated_clicks(sim_session_dir, sim_seq, tmp_path):
    """Noisy clicks -> CSV -> triangulation with the 2 px filter -> errors of
    an annotation that is the ground truth shifted by 3 mm, and of the noisy init."""
    from egopressure.stages.contract import StageRef
    from egopressure.synth import load_groundtruth

    clicks = simulate_clicks(sim_session_dir, sim_seq.name, noise_px=0.3, seed=3)
    csv_path = write_clicks(clicks, tmp_path / "clicks.csv")
    gt = load_groundtruth(sim_session_dir, sim_seq.name)
    kp = gt.mesh["keypoints"].astype(np.float64) + np.array([0.003, 0.0, 0.0])
    has = np.ones(len(kp), bool)
    has[0] = False
    _write_annotation(tmp_path / "shape.h5", kp, has)
    shape = StageRef(sim_seq.name, "shape", "k", str(tmp_path / "shape.h5"))
    refs = {"ingest": sim_seq.ingest, "sync": sim_seq.sync, "init": sim_seq.init, "shape": shape}
    r = evaluate_against_clicks(refs, csv_path)
    assert r["annotation_stage"] == "shape" and r["clicks"] == len(clicks)
    assert r["tips_kept"] + r["tips_dropped_single_view"] + r["tips_dropped_reprojection"] == r["tips_clicked"]
    assert r["tips_kept"] >= 10 and r["tips_dropped_reprojection"] >= 0
    assert r["tips_not_annotated"] == sum(1 for f in r["per_tip"]["frame"] if f == 0)
    a = r["annotation"]
    assert a["n"] == r["tips_kept"] - r["tips_not_annotated"]
    assert 2.0 < a["median_mm"] < 4.0 and 2.0 < a["mean_mm"] < 4.5, a
    assert r["init"]["mean_mm"] > a["mean_mm"] + 2.0, r["init"]
    json.dumps(r)
    pooled = pool_evaluations([r, r])
    assert pooled["tips_kept"] == 2 * r["tips_kept"]
    assert pooled["annotation"]["mean_mm"] == pytest.approx(a["mean_mm"])
    # 1.5 px of click noise in this 320 x 180 image (12 px at the rig's 2560 x 1440) with gross
    # mistakes: the 2 px filter rejects views and drops tips; what it keeps is still within ~1 cm
    noisy = simulate_clicks(sim_session_dir, sim_seq.name, noise_px=1.5, seed=4, outlier_prob=0.1)
    r2 = evaluate_against_clicks(refs, noisy)
    assert r2["tips_dropped_reprojection"] > 0 and r2["views_rejected"] > 0
    assert r2["tips_kept"] < r["tips_kept"]
    assert r2["annotation"]["n"] > 0 and r2["annotation"]["median_mm"] < 12.0
