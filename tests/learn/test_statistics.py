"""Dataset statistics: the JSON summary against direct computations, the plots."""

import json

import cv2
import numpy as np
import pytest

from egopressure.learn.datasets import annotated_sequences
from egopressure.learn.statistics import StatisticsConfig, dataset_statistics, vertex_pressure

SEQ = "p_001_index_press_high_right"


def test_vertex_pressure_is_the_max_over_the_texels_of_its_faces():
    texel_vertices = np.array([[0, 1, 2], [2, 3, 4], [0, 0, 0], [4, 4, 4]])
    valid = np.array([True, True, True, False])
    uv = np.array([[[3.0, 5.0], [1.0, 9.0]]])  # texels 0..3; texel 3 is not covered
    out = vertex_pressure(uv, texel_vertices, valid, num_vertices=6)
    np.testing.assert_array_equal(out[0], [3.0, 3.0, 5.0, 5.0, 5.0, 0.0])


def test_dataset_statistics_report(sim_session_dir, tmp_path):
    from egopressure.io.frames import SequenceFrames
    from egopressure.synth.gt_store import build_groundtruth_workspace

    ws = sim_session_dir.parent / "gt-workspace"
    build_groundtruth_workspace(sim_session_dir, ws, sequences=[SEQ])
    seqs = annotated_sequences(ws, [SEQ])
    files, s = dataset_statistics(seqs, tmp_path / "stats", StatisticsConfig(tsne_max_frames=500))
    assert set(files) == {"sequence_lengths", "vertex_contact_ratio", "vertex_max_pressure", "betas", "pose_tsne",
                          "statistics"}
    for name, path in files.items():
        if path.endswith(".png"):
            img = cv2.imread(path)
            assert img is not None and img.shape[0] > 100 and img.std() > 5, name
    saved = json.loads(open(files["statistics"]).read())
    assert saved["scalars"] == pytest.approx(s["scalars"])
    with SequenceFrames(seqs[0].ingest, seqs[0].sync, seqs[0].tracking) as fr:
        kpa = fr.pressure_kpa()
        T = len(fr)
    contact = (kpa.reshape(T, -1).max(1) > 0.5).sum()
    assert s["scalars"]["frames"] == T and s["scalars"]["contact_frames"] == contact
    assert s["scalars"]["contact_frame_share"] == pytest.approx(contact / T)
    assert s["per_gesture"]["index_press_high"]["mean_length_s"] == pytest.approx(T / 30.0)
    ratio = np.array(s["vertex"]["contact_ratio"])
    assert ratio.shape == (778,) and 0 <= ratio.min() and ratio.max() <= 1 and ratio.max() > 0
    # an index press: the most-touching vertices are at the index fingertip
    from egopressure.hand.loader import load_hand_model

    tip = load_hand_model("synthetic", "right").tip_vertex_ids[1]
    template = np.asarray(load_hand_model("synthetic", "right").v_template)
    top = np.argsort(-ratio)[:5]
    assert np.linalg.norm(template[top] - template[tip], axis=1).max() < 0.03
    assert len(s["betas"]["median"]) == 1 and len(s["betas"]["median"][0]) == 10
