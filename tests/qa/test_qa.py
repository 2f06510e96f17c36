"""The QA stage and report (egopressure.qa)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "fit"))

from egopressure.qa.config import QaConfig  # noqa: E402
from egopressure.qa.metrics import (FLAG_DEPTH, FLAG_GROUNDTRUTH, FLAG_MASK, FLAG_NOT_ANNOTATED,  # noqa: E402
                                    FLAG_PRESSURE, losses_by_stages, match_timeline, qa_flags)


def test_perfect_masks_give_zero_mask_loss():
    """A constructed case: the target masks and depth are the hard render of
    the same mesh, so L_M = L_D = 0; a shifted mesh has L_M > 0."""
    from egopressure.fit.objective import RenderObjective
    from egopressure.fit.observations import FrameViews
    from egopressure.hand import HandLayer
    from egopressure.hand.synthetic import synthetic_hand
    from egopressure.qa.config import QaConfig

    model = synthetic_hand("right")
    obj = RenderObjective(QaConfig(depth_culling=False).render_config(), model)
    with torch.no_grad():
        v = HandLayer(model)(torch.zeros(1, 10), full_pose=torch.zeros(1, 48), transl=torch.tensor([[0.0, 0.0, 0.5]])).vertices
    S = 48
    K = torch.tensor([[[300.0, 0, S / 2], [0, 300.0, S / 2], [0, 0, 1]]]).expand(1, 2, 3, 3)
    R = torch.eye(3).expand(1, 2, 3, 3).clone()
    R[0, 1] = torch.tensor([[1.0, 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]])
    T = torch.zeros(1, 2, 3)
    T[0, 1] = torch.tensor([0.0, 0.3, 0.1])
    empty = torch.zeros(1, 2, S, S)
    views = FrameViews(np.array([0]), K, R, T, torch.ones(1, 2, dtype=torch.bool), empty, torch.zeros(1, 2, S, S, 3),
                       empty, torch.ones(1, 2, S, S, dtype=torch.bool), None)
    ev = obj.evaluate_hard(v, views)
    assert ev["mask"].sum() > 50
    views.mask, views.depth = ev["mask"], ev["depth"]
    ev2 = obj.evaluate_hard(v, views)
    assert torch.allclose(ev2["L_M"], torch.zeros(1, 2)) and torch.allclose(ev2["L_D"], torch.zeros(1, 2), atol=1e-6)
    ev3 = obj.evaluate_hard(v + torch.tensor([0.02, 0.0, 0.0]), views)
    assert (ev3["L_M"] > 0.2).all()


def test_losses_by_stages_table_on_constructed_values():
    lm = {"init": np.array([[0.4, 0.6], [0.2, np.nan], [0.9, 0.9]]), "pose": np.full((3, 2), 0.1),
          "shape": np.full((3, 2), 0.05)}
    ld = {k: v * 2 for k, v in lm.items()}
    ann = np.array([True, True, False])
    contact = np.array([True, False, True])
    t = losses_by_stages({"L_M": lm, "L_D": ld}, ann, contact)
    assert t["L_M"]["overall"]["init"] == pytest.approx(0.4)  # (0.4 + 0.6 + 0.2) / 3 views; frame 2 not annotated
    assert t["L_M"]["with_contact"]["init"] == pytest.approx(0.5)
    assert t["L_M"]["without_contact"]["init"] == pytest.approx(0.2)
    assert t["L_D"]["overall"]["shape"] == pytest.approx(0.1)
    assert t["counts"]["overall"] == {"n_frames": 2, "n_views": 4}


def test_flags_raised_on_a_bad_frame():
    cfg = QaConfig()
    lm = np.array([0.1, 0.9, 0.1, np.nan, 0.1])
    ld = np.array([0.1, 0.1, 0.8, np.nan, 0.1])
    iou = np.array([np.nan, 0.9, 0.9, np.nan, 0.1])
    ann = np.array([True, True, True, False, True])
    mpjpe = np.array([5.0, 5.0, 5.0, np.nan, 40.0])
    f = qa_flags(lm, ld, iou, ann, mpjpe, cfg)
    assert f.tolist() == [0, FLAG_MASK, FLAG_DEPTH, FLAG_NOT_ANNOTATED, FLAG_PRESSURE | FLAG_GROUNDTRUTH]


def test_match_timeline():
    gt = np.array([0, 33333, 66666, 99999])
    k = match_timeline(np.array([33000, 100100, 200000, -20]), gt, 16000)
    assert k.tolist() == [1, 3, -1, 0]


# -- the stage on the tiny simulated session ------------------------------------------------


@pytest.fixture(scope="module")
def annotated(sim_session_dir, tmp_path_factory):
    from shape_fixture import annotated_workspace

    return annotated_workspace(sim_session_dir, tmp_path_factory.getbasetemp() / "annotated_ws")


def test_qa_stage_layout_and_table(annotated):
    with h5py.File(annotated.qa.path) as f:
        names = list(f["frame_metrics"].attrs["metric_names"])
        fm = f["frame_metrics"][()]
        flags = f["flags"][()]
        table = json.loads(f.attrs["table_json"])
    with h5py.File(annotated.shape.path) as f:
        ann = f["has_annotation"][()]
    T = len(ann)
    assert fm.shape == (T, len(names)) and flags.shape == (T,) and flags.dtype == np.uint8
    for s in ("init", "pose", "shape"):
        for m in ("L_M", "L_D", "mpjpe_mm", "tips_mm", "v2v_mm"):
            assert f"{m}_{s}" in names
    assert "pressure_contact_iou" in names and "contact" in names
    col = {n: fm[:, i] for i, n in enumerate(names)}
    assert np.isfinite(col["L_M_shape"][ann]).all() and (col["L_M_shape"][ann] >= 0).all()
    assert np.isnan(col["L_M_shape"][~ann]).all()
    assert ((flags[~ann] & FLAG_NOT_ANNOTATED) != 0).all()
    # errors against the simulator's ground truth are finite and plausible (mm)
    for s in ("init", "pose", "shape"):
        assert np.isfinite(col[f"mpjpe_mm_{s}"][ann]).all() and 0 < np.nanmean(col[f"mpjpe_mm_{s}"][ann]) < 50
        assert table["groundtruth"][f"tips_mm_{s}"] == pytest.approx(np.mean(col[f"tips_mm_{s}"][ann]), rel=1e-5)
    for metric in ("L_M", "L_D"):
        for row in ("overall", "with_contact", "without_contact"):
            assert set(table[metric][row]) == {"init", "pose", "shape"}
    assert table["L_M"]["overall"]["shape"] == pytest.approx(np.nanmean(
        np.asarray([col["L_M_shape"]])), abs=0.05)
    assert table["groundtruth"]["frames_matched"] == T


def test_qa_flags_a_frame_whose_mesh_is_off(annotated, tmp_path):
    """Move one frame's annotated mesh 4 cm: that frame is flagged (mask loss), the others are not more flagged."""
    from egopressure.io.store import SequenceStore
    from egopressure.stages.contract import StageRef
    from egopressure.stages.qa import run_qa

    seq = annotated.seq
    bad_path = tmp_path / "shape_bad.h5"
    shutil.copy(annotated.shape.path, bad_path)
    with h5py.File(bad_path, "r+") as f:
        ann = f["has_annotation"][()]
        t = int(np.flatnonzero(ann)[len(np.flatnonzero(ann)) // 2])
        v = f["vertices"][()]
        v[t] += np.array([0.04, 0.0, 0.0], np.float32)
        f["vertices"][...] = v
        f.attrs["stage_key"] = "bad-" + annotated.shape.key  # another output, another key
    bad = StageRef(seq.name, "shape", "bad-" + annotated.shape.key, str(bad_path))
    out_store = SequenceStore(tmp_path / "store", seq.name)
    r = run_qa(out_store, seq.ingest, seq.sync, seq.init, annotated.pose, bad, QaConfig())
    with h5py.File(r.ref.path) as f:
        flags = f["flags"][()]
    with h5py.File(annotated.qa.path) as f:
        good = f["flags"][()]
    assert flags[t] & FLAG_MASK and not good[t] & FLAG_MASK
    others = np.arange(len(flags)) != t
    assert ((flags[others] & FLAG_MASK) == (good[others] & FLAG_MASK)).all()


def test_report_written_with_the_table(annotated, tmp_path):
    from egopressure.qa.report import write_report

    page = write_report(annotated.root, tmp_path / "reports")
    assert page.is_file() and page.suffix == ".html"
    md = (tmp_path / "reports" / "report.md").read_text()
    html = page.read_text()
    for text in (md, html):
        assert "Losses by Stages" in text and "With Contact" in text and "Without Contact" in text
        assert annotated.seq.name in text and "Pose. + Shape." in text
    pngs = sorted(p.name for p in (tmp_path / "reports").glob("*.png"))
    stem = annotated.seq.store.file_stem  # <session>--<sequence>: two sessions' images never collide
    assert stem == f"{annotated.seq.store.session}--{annotated.seq.name}"
    assert {f"{stem}_{k}.png" for k in ("overlay", "uv_pressure", "pad_pressure", "views", "losses")} <= set(pngs)
    assert "images failed" not in md
    import cv2

    grid = cv2.imread(str(tmp_path / "reports" / f"{stem}_views.png"))
    assert grid.shape[1] >= 7 * 200  # every static view is a column
    from egopressure.io.store import StoreError

    with pytest.raises(StoreError, match="no sequence 'no-such-sequence'"):
        write_report(annotated.root, tmp_path / "none", sequences=["no-such-sequence"])
    assert not (tmp_path / "none" / "report.md").exists()
