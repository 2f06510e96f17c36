"""QA against the rendered hand (`SequenceGroundTruth.true_surface`) when the
simulator rendered the fine hand (`egopressure.synth.fine_hand`): keypoints
keypoint to keypoint (tips = the nail-tip points), V2V as the distance of
each fitted vertex to the nearest point of the fine surface
(`egopressure.qa.metrics.V2V_DEFINITIONS`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "fit"))

from egopressure.qa.metrics import (STAGES, V2V_DEFINITIONS, closest_points_on_triangles,  # noqa: E402
                                    surface_distance_mm, v2v_mm, vertex_to_surface_mm)

SEQ = "p_001_index_press_high_right"


def _brute_force_mm(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    return np.array([1000 * np.linalg.norm(closest_points_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2]) - p,
                                           axis=1).min() for p in points])


def test_closest_points_on_a_triangle_by_region():
    a, b, c = np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    p = np.array([[0.2, 0.2, 0.5],  # above the face
                  [-1.0, -1.0, 0.0],  # beyond vertex a
                  [2.0, -0.5, 0.0],  # beyond vertex b
                  [0.5, -1.0, 1.0],  # beyond edge ab
                  [1.0, 1.0, 0.0]])  # beyond edge bc
    q = closest_points_on_triangles(p, a, b, c)
    np.testing.assert_allclose(q, [[0.2, 0.2, 0], [0, 0, 0], [1, 0, 0], [0.5, 0, 0], [0.5, 0.5, 0]], atol=1e-12)


def test_surface_distance_is_exact_on_the_fine_hand():
    """Against every triangle (brute force): points near the surface (fitted
    vertices are), far from it, and on it."""
    from egopressure.hand.synthetic import synthetic_hand
    from egopressure.synth.fine_hand import fine_hand

    hand = fine_hand("right")
    v = hand.rest(np.zeros(10)).vertices
    rng = np.random.default_rng(3)
    near = np.asarray(synthetic_hand("right").v_template)[::4] + rng.normal(0, 0.002, (195, 3))
    far = v.mean(0) + rng.normal(0, 0.05, (40, 3))
    pts = np.concatenate([near, far])
    d = surface_distance_mm(pts, v, hand.faces)
    np.testing.assert_allclose(d, _brute_force_mm(pts, v, hand.faces), atol=1e-9)
    assert surface_distance_mm(v[::7], v, hand.faces).max() < 1e-9
    # fewer candidates only change how often the exact fallback runs, not the result
    np.testing.assert_allclose(surface_distance_mm(pts, v, hand.faces, spacing_m=0.003, candidates=2), d, atol=1e-9)
    with pytest.raises(ValueError, match="no faces"):
        surface_distance_mm(pts, v, np.zeros((0, 3), np.int64))


def test_vertex_to_surface_frames_and_missing_values():
    from egopressure.synth.fine_hand import fine_hand

    hand = fine_hand("right")
    v = hand.rest(np.zeros(10)).vertices
    surface = np.stack([v, v + [0.0, 0.0, 0.01], np.full_like(v, np.nan)])
    mesh = np.stack([v[:778], v[:778], v[:778]])
    mesh_nan = mesh.copy()
    mesh_nan[0, 5] = np.nan
    a, b = vertex_to_surface_mm([mesh, mesh_nan], surface, hand.faces)
    assert a[0] < 1e-9  # the surface's own vertices lie on it
    assert 0 < a[1] <= 10.0 + 1e-9  # the surface moved 1 cm: no vertex is farther than that
    assert np.isnan(a[2]) and np.isnan(b[0]) and b[1] == pytest.approx(a[1])  # no surface / a missing vertex
    with pytest.raises(ValueError, match="frames"):
        vertex_to_surface_mm([mesh[:2]], surface, hand.faces)


def test_fitter_sessions_keep_vertex_to_vertex():
    """The QA's V2V of a "fitter" session is the index-matched mean, unchanged."""
    from egopressure.stages.qa import _v2v_columns

    rng = np.random.default_rng(0)
    truth = rng.normal(0, 0.05, (4, 778, 3))
    meshes = {s: truth + rng.normal(0, 0.002, truth.shape) for s in STAGES}
    cols = _v2v_columns(meshes, truth, np.zeros((1, 3), np.int64), "fitter")
    for s in STAGES:
        np.testing.assert_array_equal(cols[s], v2v_mm(meshes[s], truth))
    with pytest.raises(ValueError, match="hand_surface"):
        _v2v_columns(meshes, truth, np.zeros((1, 3), np.int64), "scan")


# -- a fine tiny session ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fine_session(tmp_path_factory):
    from egopressure.synth.config import sim_preset
    from egopressure.synth.session import simulate_session

    out = tmp_path_factory.mktemp("fine") / "session"
    simulate_session(out, sim_preset("tiny", hand_surface="fine", calibration=False, frames_per_sequence=14,
                                     workers=1))
    return out


@pytest.mark.slow
def test_stand_in_is_off_the_fine_surface_by_about_the_floor(fine_session):
    """The 778-vertex model at the driving parameters (the ground truth's `mesh/`
    stand-in) against the fine surface: > 0 and of the representation floor's
    order (it is not fitted, so above the floor); the fine surface against
    itself: 0."""
    from egopressure.synth.groundtruth import load_groundtruth

    gt = load_groundtruth(fine_session, SEQ)
    v, faces, kp = gt.true_surface()
    assert gt.hand_surface == "fine" and v.shape[1] > 778
    frames = np.arange(0, gt.n_frames, 3)
    stand, own = vertex_to_surface_mm([gt.mesh["vertices"][frames].astype(np.float64),
                                       v[frames].astype(np.float64)], v[frames], faces)
    assert np.isfinite(stand).all() and 0.8 < stand.mean() < 6.0
    assert own.max() < 1e-6
    # its keypoints are the fine skeleton's, not the stand-in's
    assert np.linalg.norm(kp - gt.mesh["keypoints"], axis=-1).mean() > 0.001


@pytest.mark.slow
def test_annotation_errors_measure_against_the_fine_truth(fine_session, tmp_path):
    from egopressure.io.store import Workspace
    from egopressure.learn.datasets import annotated_sequences
    from egopressure.synth.groundtruth import load_groundtruth
    from egopressure.synth.gt_store import annotation_errors, build_groundtruth_workspace

    ws = tmp_path / "gt-ws"
    build_groundtruth_workspace(fine_session, ws, sequences=[SEQ])
    seqs = annotated_sequences(ws, [Workspace(ws).sequence(SEQ).id])
    errs = annotation_errors(seqs, seqs)  # the stand-in annotation against the fine truth
    assert errs["v2v_definition"] == V2V_DEFINITIONS["fine"]
    assert errs["frames"] > 0 and 0.8 < errs["v2v_mm"] < 6.0
    gt = load_groundtruth(fine_session, SEQ)
    with h5py.File(seqs[0].sync.path) as f:
        k = f["timeline/trigger_index"][()]
    mp = 1000 * np.linalg.norm(gt.mesh["keypoints"][k] - gt.surface["keypoints"][k], axis=-1).mean()
    assert errs["mpjpe_mm"] == pytest.approx(mp, rel=1e-4) and errs["mpjpe_mm"] > 1.0


@pytest.mark.slow
def test_qa_stage_on_a_fine_session(fine_session, tmp_path_factory):
    """The QA stage's tips / MPJPE use the fine keypoints and its V2V the fine
    surface, and the table names the definition."""
    from shape_fixture import annotated_workspace

    from egopressure.qa.config import QaConfig
    from egopressure.qa.metrics import match_timeline
    from egopressure.synth.groundtruth import load_groundtruth

    a = annotated_workspace(fine_session, tmp_path_factory.getbasetemp() / "fine_annotated_ws")
    with h5py.File(a.qa.path) as f:
        names = list(f["frame_metrics"].attrs["metric_names"])
        fm = f["frame_metrics"][()]
        table = json.loads(f.attrs["table_json"])
    col = {n: fm[:, i] for i, n in enumerate(names)}
    assert table["groundtruth_definitions"] == {"hand_surface": "fine", "v2v_mm": V2V_DEFINITIONS["fine"]}
    gt = load_groundtruth(fine_session, a.seq.name)
    with h5py.File(a.shape.path) as f:
        ann = f["has_annotation"][()].astype(bool)
        verts, joints = f["vertices"][()], f["joint_position"][()]
    with h5py.File(a.seq.sync.path) as f:
        os_us = f["timeline/os_timestamp_us"][()]
    k = match_timeline(os_us, gt.timeline["os_time_us"], QaConfig().groundtruth_max_dt_us)
    assert (k >= 0).all()
    t = np.flatnonzero(ann)[:4]
    v, faces, kp = gt.true_surface()
    want = vertex_to_surface_mm([verts[t].astype(np.float64)], v[k[t]], faces)[0]
    np.testing.assert_allclose(col["v2v_mm_shape"][t], want, rtol=1e-4)
    tips = [4, 8, 12, 16, 20]
    np.testing.assert_allclose(col["tips_mm_shape"][t], 1000 * np.linalg.norm(
        joints[t][:, tips] - kp[k[t]][:, tips], axis=-1).mean(-1), rtol=1e-4)
    np.testing.assert_allclose(col["mpjpe_mm_shape"][t], 1000 * np.linalg.norm(
        joints[t] - kp[k[t]], axis=-1).mean(-1), rtol=1e-4)
    # V2V here is to the nearest surface point: below the index-matched error against the stand-in
    assert (col["v2v_mm_shape"][t] < v2v_mm(verts[t], gt.mesh["vertices"][k[t]])).all()
