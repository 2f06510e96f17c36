"""The fine simulated hand (`egopressure.synth.fine_hand`): a surface the fitter's model cannot represent."""

from __future__ import annotations

import numpy as np
import pytest

from egopressure.hand import anatomy
from egopressure.hand.mesh import boundary_loops, is_edge_manifold
from egopressure.synth.fine_hand import (
    METACARPAL_SCALE, NAIL_HEIGHT_M, PALM_ARCH_M, FineHandRig, FineUVPressureSampler, fine_hand, loop_subdivision,
    red_green_refinement,
)
from egopressure.synth.raster import vertex_normals
from egopressure.synth.representation_floor import surface_distance_mm


@pytest.fixture(scope="module")
def hand():
    return fine_hand("right")


@pytest.fixture(scope="module")
def rig(hand):
    return FineHandRig(hand, np.zeros(10))


def test_subdivision_matrices_are_partitions_of_unity():
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    S, f1, _ = loop_subdivision(faces, 4)
    assert S.shape == (4 + 5, 4) and len(f1) == 8
    np.testing.assert_allclose(np.asarray(S.sum(axis=1)).ravel(), 1.0)
    R, f2 = red_green_refinement(f1, S.shape[0], np.arange(len(f1)) == 0)
    np.testing.assert_allclose(np.asarray(R.sum(axis=1)).ravel(), 1.0)
    assert is_edge_manifold(f2) and len(f2) > len(f1)


def test_fine_surface_is_denser_and_closed_but_the_wrist(hand):
    assert hand.num_vertices >= 4 * 778
    assert is_edge_manifold(hand.faces)
    loops = boundary_loops(hand.faces)
    assert len(loops) == 1 and len(loops[0]) == 32  # the wrist opening, its 16 edges split
    rest = hand.rest(np.zeros(10))
    n = vertex_normals(rest.vertices, hand.faces)
    out = ((rest.vertices - rest.vertices.mean(0)) * n).sum(1) > 0
    assert out.mean() > 0.7  # outward winding kept


def test_skeleton_and_weights_differ_from_the_fitters(hand):
    m = hand.model
    rest = hand.rest(np.zeros(10))
    J = np.asarray(m.J_regressor) @ np.asarray(m.v_template)
    np.testing.assert_allclose(rest.joints, J)
    offset = np.linalg.norm(rest.centres[1:] - rest.scaled_joints[1:], axis=1)
    assert offset.min() > 0.002 and offset.max() < 0.010  # rotation centres: a few mm, every digit joint
    moved = np.linalg.norm(rest.centres[1:] - J[1:], axis=1)
    assert moved.min() > 0.001 and moved.max() < 0.016  # with the bone scaling and the palm arch
    p = np.asarray(m.parents)
    ratio = np.linalg.norm(rest.scaled_joints[1:] - rest.scaled_joints[p[1:]], axis=1) / \
        np.linalg.norm(J[1:] - J[p[1:]], axis=1)
    assert np.abs(ratio - 1).max() > 0.05 and np.abs(ratio - 1).max() <= 0.12 + 1e-9
    assert np.abs(ratio[[0, 3, 6, 9]] - 1).max() > 0.02  # metacarpals too (where the fingers sit on the palm)
    for j in (4, 10):  # the deeper palm arch lifts the middle and ring MCPs dorsally (+y), nothing else
        lift = rest.scaled_joints[j] - (J[0] + METACARPAL_SCALE[j] * (J[j] - J[0]))
        assert lift[1] > 0.6 * PALM_ARCH_M and np.abs(lift[[0, 2]]).max() < 1e-12
    w_up = hand.upsample_attribute(np.asarray(m.weights))
    np.testing.assert_allclose(hand.weights.sum(1), 1.0)
    assert np.abs(hand.weights - w_up).max() > 0.1


def test_nails_and_creases_are_measurable(hand):
    detail = hand.rest(np.zeros(10))
    plain = hand.rest(np.zeros(10), details=False)
    n = vertex_normals(plain.vertices, hand.faces)
    h = ((detail.vertices - plain.vertices) * n).sum(1)
    tips = plain.vertices[np.asarray(hand.model.tip_vertex_ids)]
    for k, name in enumerate(anatomy.TIP_ORDER):
        near = np.linalg.norm(plain.vertices - tips[k], axis=1) < 0.02
        plate = near & (detail.nail > 0.95)
        assert plate.sum() >= 5, name
        # The plate stands NAIL_HEIGHT_M above the skin around it (relief is ~0 on the dorsal fingertip).
        assert np.median(h[plate]) == pytest.approx(NAIL_HEIGHT_M, abs=0.00015), name
        assert (h[near & (detail.nail < 0.05) & (n[:, 1] > 0.5)] < 0.0002).all(), name
    grooves = detail.crease > 0.0003
    assert grooves.sum() >= 30
    assert (h[grooves & (detail.nail == 0)] < -0.0002).mean() > 0.8  # creases are grooves


def test_ground_truth_tips_are_nail_tip_surface_points(hand, rig):
    from egopressure.hand import poses

    fp = np.concatenate([np.zeros((2, 3)), np.stack([poses.named_pose("flat"), poses.named_pose("cupped")])], 1)
    out = rig.forward(fp, np.array([[0.01, 0.02, -0.03], [0.0, 0.0, 0.0]]))
    assert out.vertices.shape == (2, hand.num_vertices, 3) and out.keypoints.shape == (2, 21, 3)
    tips_kp = out.keypoints[:, [4, 8, 12, 16, 20]]
    np.testing.assert_allclose(tips_kp, out.vertices[:, hand.nail_tip_ids])
    for t in range(2):
        assert surface_distance_mm(tips_kp[t], out.vertices[t], hand.faces).max() < 1e-6
    rest = hand.rest(np.zeros(10))
    assert (rest.nail[hand.nail_tip_ids] >= 0.5).all()
    apex = rest.vertices[np.asarray(hand.model.tip_vertex_ids)]
    # Dorsal of the fitter's tip vertex (the pad apex) by 2-5 mm: on the nail's front edge.
    d = rest.vertices[hand.nail_tip_ids] - apex
    assert (np.linalg.norm(d, axis=1) > 0.002).all() and (np.linalg.norm(d, axis=1) < 0.006).all()


def _palm_down(rig, depth_m: float):
    from scipy.spatial.transform import Rotation

    from egopressure.hand import poses

    orient = Rotation.from_euler("x", -90, degrees=True).as_rotvec()  # canonical palm (-y) -> world +z (down)
    fp = np.concatenate([orient, poses.named_pose("flat")])[None]
    out = rig.forward(fp)
    v = out.vertices[0]
    transl = np.array([0.0, 0.0, depth_m]) - np.array([*v[:, :2].mean(0), v[:, 2].max()])
    return rig.forward(fp, transl[None])


def test_contact_flattens_and_bulges(rig):
    pose = _palm_down(rig, 0.003)
    v, n = pose.vertices[0], pose.normals[0]
    assert v[:, 2].max() == pytest.approx(0.003)
    s = rig.deform_on_pad(v, n)
    d = v + s[:, None] * n
    assert d[:, 2].max() < 1e-4  # nothing below the pad beyond 0.1 mm
    flat = np.abs(d[:, 2]) < 1e-6
    assert flat.sum() > 20  # the thumb pad (lowest in the flat pose) lies on the plane
    assert s.max() > 2e-4  # displaced tissue bulges outward beside the patch
    bulging = s > 1e-4
    assert (d[bulging, 2] <= 1e-9).all()
    hover = _palm_down(rig, -0.002)
    assert not rig.deform_on_pad(hover.vertices[0], hover.normals[0]).any()


def test_uv_sampler_lies_on_the_fine_surface(hand):
    rest = hand.rest(np.zeros(10))
    uv = FineUVPressureSampler(hand)
    p = uv.surface_points(rest.vertices)
    assert len(p) == uv.texel_mask.sum()
    d = surface_distance_mm(p[::20], rest.vertices, hand.faces)
    assert np.median(d) < 0.05 and d.max() < 0.6


@pytest.mark.slow
def test_representation_floor_is_above_1mm():
    """Two of the default poses (flat and fist), 600 steps: 1.23 mm measured, as at 1000 steps (1.22) and
    close to the default figure (1.19 mm, four poses, 1000 steps); a fit from the driving parameters that
    has not converged would read high, so the fit must also have improved on them by far (2.21 mm)."""
    from egopressure.synth.representation_floor import representation_floor

    r = representation_floor(poses=("flat", "fist"), steps=600)
    assert np.mean(r.loss_curve[-20:]) < 0.5 * r.loss_curve[0]  # the fit converged well below its start
    assert r.mean_mm < 0.7 * r.start_mean_mm
    assert r.mean_mm >= 1.1


@pytest.mark.slow
def test_fine_session_ground_truth(tmp_path):
    from egopressure.synth.config import sim_preset
    from egopressure.synth.groundtruth import load_groundtruth
    from egopressure.synth.session import simulate_session

    cfg = sim_preset("tiny", hand_surface="fine", calibration=False, frames_per_sequence=14, workers=1)
    session = simulate_session(tmp_path / "s", cfg)
    gt = load_groundtruth(session, "p_001_index_press_high_right")
    hand = fine_hand("right")
    K = gt.n_frames
    assert gt.hand_surface == "fine" and gt.attrs["hand_surface"] == "fine"
    assert gt.surface["vertices"].shape == (K, hand.num_vertices, 3)
    assert gt.mesh["vertices"].shape == (K, 778, 3)  # the fitter's stand-in at the driving parameters
    np.testing.assert_array_equal(gt.surface["nail_tip_ids"], hand.nail_tip_ids)
    v, f, kp = gt.true_surface()
    assert v.shape[1] == hand.num_vertices and len(f) == len(hand.faces)
    np.testing.assert_allclose(kp[:, [4, 8, 12, 16, 20]], v[:, hand.nail_tip_ids], atol=1e-6)
    pressing = np.flatnonzero(gt.timeline["force_n"] > 0)
    assert len(pressing)
    k = pressing[np.argmax(gt.timeline["penetration_m"][pressing])]
    assert gt.timeline["penetration_m"][k] > 0.001
    assert v[k][:, 2].max() < 2e-4  # the fine surface is flattened on the pad
    # The stand-in differs from the truth by the representation gap (mm, not µm).
    gap = surface_distance_mm(gt.mesh["vertices"][k], v[k], f).mean()
    assert 0.5 < gap < 10
    assert gt.pressure["uv_kpa"][k].max() > 0
