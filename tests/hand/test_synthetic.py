"""egopressure.hand.synthetic: MANO's shapes, a watertight-but-wrist mesh, a sane rig, frame, UV, mirror."""

import numpy as np
import pytest
import torch

from egopressure.hand import anatomy, mesh
from egopressure.hand.lbs import HandLayer
from egopressure.hand.model import mirror_axis_angle
from egopressure.hand.poses import named_poses
from egopressure.hand.synthetic import SHAPE_DIRECTIONS, UV_PALMAR_SHARE, articulation_pca, synthetic_hand

F64 = torch.float64


@pytest.fixture(scope="module")
def right():
    return synthetic_hand("right")


@pytest.fixture(scope="module")
def left():
    return synthetic_hand("left")


def _pose(layer, articulation, betas=None):
    full = torch.as_tensor(np.concatenate([np.zeros(3), articulation]))[None]
    b = torch.zeros(1, 10, dtype=F64) if betas is None else torch.as_tensor(betas, dtype=F64)[None]
    return layer(b, full).vertices[0].numpy()


def test_has_exactly_manos_array_shapes(right):
    assert right.v_template.shape == (778, 3)
    assert right.shapedirs.shape == (778, 3, 10)
    assert right.posedirs.shape == (778, 3, 135)
    assert right.J_regressor.shape == (16, 778)
    assert right.weights.shape == (778, 16)
    assert right.faces.shape == (1538, 3)
    assert right.hands_components.shape == (45, 45) and right.hands_mean.shape == (45,)
    np.testing.assert_array_equal(right.parents, anatomy.PARENTS)
    assert right.uv_faces.shape == (1538, 3) and right.uv_coords.shape[1] == 2
    assert synthetic_hand("right") is right  # cached


def test_surface_is_closed_but_for_one_16_edge_wrist_loop(right):
    edges, counts = mesh.edge_face_counts(right.faces)
    assert set(np.unique(counts)) == {1, 2}
    assert mesh.is_edge_manifold(right.faces)  # every half-edge once: consistent orientation
    loops = mesh.boundary_loops(right.faces)
    assert len(loops) == 1 and len(loops[0]) == 16
    # The wrist loop is planar, at the proximal end (+x) of the hand.
    wrist = right.v_template[loops[0]]
    assert np.ptp(wrist[:, 0]) < 1e-9 and wrist[0, 0] > right.v_template[:, 0].max() - 1e-9
    # Euler: a disk has V - E + F = 1.
    assert right.num_vertices - len(edges) + right.num_faces == 1
    # No degenerate triangles, no duplicate faces.
    assert mesh.face_areas(right.v_template, right.faces).min() > 1e-8
    assert len(np.unique(np.sort(right.faces, axis=1), axis=0)) == right.num_faces


@pytest.mark.parametrize("side", ["right", "left"])
def test_faces_point_outwards(side):
    model = synthetic_hand(side)
    v, f = mesh.cap_boundary_loops(model.v_template, model.faces)
    assert mesh.is_edge_manifold(f) and len(mesh.boundary_edges(f)) == 0
    volume = mesh.signed_volume(v, f)
    assert 2.0e-4 < volume < 6.0e-4  # m^3: an adult hand is ~300-500 ml


def test_rest_pose_and_named_poses_do_not_self_intersect(right, left):
    assert len(mesh.self_intersections(right.v_template, right.faces)) == 0
    layer_r, layer_l = HandLayer(right), HandLayer(left)
    for name, art in named_poses().items():
        assert len(mesh.self_intersections(_pose(layer_r, art), right.faces)) == 0, name
    # The left hand is a mirror image: spot-check two poses.
    for name in ("pinch", "fist"):
        v = _pose(layer_l, mirror_axis_angle(named_poses()[name]))
        assert len(mesh.self_intersections(v, left.faces)) == 0, name


def test_plausible_adult_dimensions_in_the_canonical_frame(right):
    v = right.v_template
    joints = right.rest_joints()
    np.testing.assert_allclose(joints[0], 0.0, atol=1e-6)  # wrist joint at the origin
    tips = v[right.tip_vertex_ids]  # thumb, index, middle, ring, pinky
    length = -tips[2, 0]  # wrist joint to middle fingertip, along -x
    assert 0.18 <= length <= 0.19
    # Palm breadth across the knuckles (z extent of the palm at the MCP level).
    palm = v[(np.abs(v[:, 0] + 0.085) < 0.006) & (v[:, 2] < 0.045)]  # z < 4.5 cm leaves the thumb out
    breadth = np.ptp(palm[:, 2])
    assert 0.08 <= breadth <= 0.09
    # Thickness of the palm at its middle: 2-4 cm.
    mid = v[(np.abs(v[:, 0] + 0.045) < 0.006) & (np.abs(v[:, 2]) < 0.01)]
    assert 0.02 < np.ptp(mid[:, 1]) < 0.04
    # Fingers along -x, thumb on +z, little finger on -z, fingertips ordered.
    assert np.all(tips[1:, 0] < -0.14) and tips[0, 2] > 0.06 and tips[4, 2] < -0.03
    assert tips[1, 2] > tips[2, 2] > tips[3, 2] > tips[4, 2]
    # Thumb opposable: it sits palmar of the finger plane and off the palm's radial side.
    assert joints[14, 1] < -0.01 and joints[14, 2] > v[np.abs(v[:, 0] + 0.05) < 0.005, 2].max() - 0.03


def test_palm_faces_minus_y_and_tips_are_digit_ends(right):
    n = mesh.vertex_normals(right.v_template, right.faces)
    v = right.v_template
    centre = (np.abs(v[:, 0] + 0.05) < 0.012) & (np.abs(v[:, 2]) < 0.015)
    palmar = centre & (v[:, 1] < 0)
    dorsal = centre & (v[:, 1] > 0)
    assert palmar.sum() >= 4 and dorsal.sum() >= 4
    assert np.all(n[palmar, 1] < -0.8) and np.all(n[dorsal, 1] > 0.8)
    # Fingertip vertices are the extreme points of their digit along its rest direction.
    for k, name in enumerate(anatomy.TIP_ORDER):
        pts = anatomy.digit_points(name)
        axis = (pts[3] - pts[2]) / np.linalg.norm(pts[3] - pts[2])
        rel = v - pts[2]
        along = np.clip(rel @ axis, 0.0, None)
        near = np.linalg.norm(rel - along[:, None] * axis, axis=1) < 0.011  # the digit's distal segment
        assert (v[right.tip_vertex_ids[k]] @ axis) >= (v[near] @ axis).max() - 1e-9, name
    # Palmar pads: at the middle fingertip the palmar side is fuller than the nail side.
    tip = anatomy.digit_points("middle")[3]
    ring = v[np.abs(v[:, 0] - (tip[0] + 0.0075)) < 0.002]  # the cross-section through the distal pad
    ring = ring[np.abs(ring[:, 2] - tip[2]) < 0.01]
    assert -(ring[:, 1].min() - tip[1]) > ring[:, 1].max() - tip[1]


def test_joint_regressor_and_skinning_weights(right):
    jr, w = right.J_regressor, right.weights
    assert jr.min() >= 0 and w.min() >= 0
    np.testing.assert_allclose(jr.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(right.rest_joints(), anatomy.rest_joints(), atol=1e-5)
    # Each joint is regressed from vertices near it (within 3.5 cm: the wrist from the wrist ring).
    for j in range(16):
        used = right.v_template[jr[j] > 1e-6]
        assert np.linalg.norm(used - right.rest_joints()[j], axis=1).max() < 0.035
    # Smooth: weights change by at most 0.4 across an edge (hard skinning would jump by 1), except at the webs between
    # fingers, whose crotch vertex is shared by two fingers (at most 0.6 there).
    e = mesh.unique_edges(right.faces)
    jump = np.abs(w[e[:, 0]] - w[e[:, 1]]).max(axis=1)
    shared_by_fingers = (np.sort(w, axis=1)[:, -2] > 0.2) & (w[:, 1:13].sum(axis=1) > 0.7)
    at_web = shared_by_fingers[e].any(axis=1)
    assert jump[~at_web].max() < 0.4 and jump.max() < 0.6
    assert np.all(w.max(axis=0) > 0.5)
    # Fingertips follow their distal joints, the wrist loop the wrist.
    for k, name in enumerate(anatomy.TIP_ORDER):
        assert w[right.tip_vertex_ids[k]].argmax() == anatomy.DIGIT_JOINTS[name][2]
    assert np.all(w[mesh.boundary_loops(right.faces)[0], 0] > 0.99)


def test_pose_correctives_act_only_around_bent_joints(right):
    pd = right.posedirs.reshape(778, 3, 15, 9)
    assert np.abs(pd).max() > 2e-4  # per unit of (R - I): mm-scale bulges at 90 deg bends
    # A flexed PIP moves vertices near it, not the palm or the other fingers.
    j = anatomy.DIGIT_JOINTS["index"][1]
    amount = np.abs(pd[:, :, j - 1]).sum(axis=(1, 2))
    moved = amount > 0.01 * amount.max()
    pip = anatomy.rest_joints()[j]
    assert np.linalg.norm(right.v_template[moved] - pip, axis=1).max() < 0.025
    # Flexing the index PIP by 90 deg bulges its knuckle outwards (dorsal side) relative to pure LBS.
    layer = HandLayer(right)
    art = np.zeros(45)
    frames = anatomy.joint_frames()
    art[3 * (j - 1): 3 * j] = frames[j][1] * np.pi / 2
    no_corr = HandLayer(right.replace(posedirs=np.zeros_like(right.posedirs)))
    delta = _pose(layer, art) - _pose(no_corr, art)
    assert np.abs(delta).max() > 5e-4 and np.abs(delta).max() < 5e-3


def test_shape_directions_are_distinct_real_changes(right):
    sd = right.shapedirs
    flat = sd.reshape(-1, 10)
    norms = np.linalg.norm(flat, axis=0)
    assert np.all(norms > 1e-3)
    corr = (flat / norms).T @ (flat / norms)
    assert np.abs(corr - np.eye(10)).max() < 0.95
    names = [d[0] for d in SHAPE_DIRECTIONS]
    v, tips = right.v_template, right.tip_vertex_ids
    # Overall size scales about the wrist joint (the origin).
    np.testing.assert_allclose(sd[:, :, names.index("scale")], 0.04 * v, atol=1e-9)
    # Finger length moves the index tip outwards but not the wrist loop.
    fl = sd[:, :, names.index("finger_length")]
    assert -fl[tips[1], 0] > 0.003 and np.abs(fl[mesh.boundary_loops(right.faces)[0]]).max() < 1e-9
    # Thumb length moves only the thumb tip of all tips.
    tl = np.linalg.norm(sd[tips, :, names.index("thumb_length")], axis=1)
    assert tl[0] > 0.002 and tl[1:].max() < 1e-9
    # Palm width widens the hand across z.
    pw = sd[:, :, names.index("palm_width")]
    assert np.corrcoef(pw[:, 2], v[:, 2])[0, 1] > 0.9
    # Shaped hands stay closed, outward and free of self-intersection: each direction at
    # +-2 and all of them at +-1.
    betas = np.full(10, 1.0)
    shaped = v + sd @ betas
    cv, cf = mesh.cap_boundary_loops(shaped, right.faces)
    assert mesh.signed_volume(cv, cf) > mesh.signed_volume(*mesh.cap_boundary_loops(v, right.faces))
    for b in (betas, -betas, *(2.0 * s * np.eye(10)[k] for k in range(10) for s in (-1, 1))):
        assert len(mesh.self_intersections(v + sd @ b, right.faces)) == 0, b


def test_uv_atlas_covers_the_unit_square_without_overlap(right):
    uv, uf = right.uv_coords, right.uv_faces
    assert uv.min() >= 0 and uv.max() <= 1
    t = uv[uf]
    signed = 0.5 * ((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1])
                    - (t[:, 1, 1] - t[:, 0, 1]) * (t[:, 2, 0] - t[:, 0, 0]))
    assert signed.min() > 0  # every triangle counter-clockwise: no flips
    # No overlap: sampled points fall in at most one triangle.
    g = np.stack(np.meshgrid(np.linspace(0, 1, 160), np.linspace(0, 1, 160)), -1).reshape(-1, 2)
    hits = np.zeros(len(g), dtype=int)
    for a, b, c in t:
        v0, v1, p = c - a, b - a, g - a
        d00, d01, d11 = v0 @ v0, v0 @ v1, v1 @ v1
        d20, d21 = p @ v0, p @ v1
        den = d00 * d11 - d01 * d01
        s = (d11 * d20 - d01 * d21) / den
        r = (d00 * d21 - d01 * d20) / den
        hits += (s > 1e-9) & (r > 1e-9) & (s + r < 1 - 1e-9)
    assert hits.max() == 1
    # Palm-side faces get the larger share of the texture, and a decent fill of the square.
    n = mesh.face_normals(right.v_template, right.faces)
    palmar = n[:, 1] < 0
    share = signed[palmar].sum() / signed.sum()
    assert share > UV_PALMAR_SHARE - 0.15
    assert signed.sum() > 0.35
    # At 224 x 224 the palmar chart is at least ~1 texel per 1.2 mm of palm.
    area3d = mesh.face_areas(right.v_template, right.faces)
    texels_per_m = 224 * np.sqrt(signed[palmar].sum() / area3d[palmar].sum())
    assert texels_per_m > 1 / 0.0012


def test_left_is_the_exact_mirror_of_right(right, left):
    m = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_array_equal(left.v_template, right.v_template * m)
    np.testing.assert_array_equal(left.faces, right.faces[:, ::-1])
    np.testing.assert_array_equal(left.J_regressor, right.J_regressor)
    np.testing.assert_array_equal(left.weights, right.weights)
    rng = np.random.default_rng(0)
    betas = torch.as_tensor(rng.normal(size=(3, 10)), dtype=F64)
    pose = torch.as_tensor(rng.normal(size=(3, 48)) * 0.5, dtype=F64)
    transl = torch.as_tensor(rng.normal(size=(3, 3)) * 0.1, dtype=F64)
    m_t = torch.as_tensor(m)
    r = HandLayer(right)(betas, pose, transl=transl)
    lft = HandLayer(left)(betas, mirror_axis_angle(pose), transl=transl * m_t)
    torch.testing.assert_close(lft.vertices, r.vertices * m_t)
    torch.testing.assert_close(lft.joints, r.joints * m_t)
    torch.testing.assert_close(lft.normals, r.normals * m_t)
    # The mirrored PCA basis expands mirrored coefficients into mirrored poses.
    coeffs = rng.normal(size=(2, 25))
    np.testing.assert_allclose(coeffs @ left.hands_components[:25], mirror_axis_angle(coeffs @ right.hands_components[:25]))


def test_pca_basis_captures_the_gesture_space(right):
    comps, mean, explained, coeffs = articulation_pca()
    np.testing.assert_array_equal(right.hands_components, comps)
    np.testing.assert_allclose(comps @ comps.T, np.eye(45), atol=1e-10)
    assert explained[24] > 0.985  # 25 components
    assert np.all(np.diff(explained) >= -1e-12)
    np.testing.assert_allclose(right.hands_mean, mean)
    # Named poses are reproduced closely by 25 components.
    from egopressure.hand.pca import project_articulation

    for name, art in named_poses().items():
        err = np.abs(project_articulation(art, comps, 25) - art).max()
        assert err < 0.2, name
    assert coeffs.shape[1] == 45
