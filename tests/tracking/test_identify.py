"""egopressure.tracking.identify: the paper's "Identify Marker" program
(egopressure.tracking.marker_rules) and the verified hypothesis search (with
egopressure.tracking.homography), on synthetic point sets."""

import numpy as np
import pytest

from egopressure.rig.camera import project_points
from egopressure.rig.markers import MarkerLayout, default_marker_layout
from egopressure.tracking.config import IdentificationConfig
from egopressure.tracking.homography import fit_homography
from egopressure.tracking.identify import identify_markers
from egopressure.tracking.marker_rules import (PAPER_ROLES, RuleFailure, derive_marker_rules, marker_rules,
                                               run_rule_program)
from tracking.marker_synth import EGO_IR, view_pose

GRID = [(az, el, roll) for az in range(0, 360, 30) for el in (30, 45, 60, 75, 90) for roll in (0, 120, 240)]


def visible_points(layout, az, el, roll, dist, rng, noise=0.1):
    """Projected markers inside the ego IR image (with distortion) plus noise,
    shuffled: (points, true layout rows)."""
    R, T = view_pose(az, el, dist, roll)
    uv = project_points(layout.positions, R, T, EGO_IR)
    inside = (uv[:, 0] > 2) & (uv[:, 0] < EGO_IR.width - 3) & (uv[:, 1] > 2) & (uv[:, 1] < EGO_IR.height - 3)
    rows = np.nonzero(inside)[0]
    rows = rows[rng.permutation(len(rows))]
    return uv[rows] + rng.normal(0, noise, (len(rows), 2)), rows, uv


def check(res, truth_rows):
    """The identification is accepted and every label is right (-1 = spurious)."""
    assert res.ok, res.reason
    assert np.array_equal(truth_rows[res.blob_index], res.marker_index)


def second_layout():
    """A second asymmetric layout with the paper's structure and other ids, in
    another order: the default one turned by 90 degrees, stretched unevenly,
    the markers off the anchor line moved by a few mm."""
    base = default_marker_layout()
    P = base.positions.copy()
    P[:, :2] = np.column_stack([-P[:, 1] * 1.3, P[:, 0] * 0.8])
    off_line = [base.index(i) for i in ("1", "3", "5", "L", "R")]
    P[off_line, :2] += np.random.default_rng(5).uniform(-0.006, 0.006, (5, 2))
    order = np.random.default_rng(6).permutation(9)
    return MarkerLayout(tuple("abcdefghi"), P[order])


def test_program_on_the_layout_itself():
    lay = default_marker_layout()
    roles, margins, cside, iside = run_rule_program(lay.plane_coordinates())
    assert [lay.ids[roles[r]] for r in PAPER_ROLES] == list(PAPER_ROLES)
    assert cside == -1  # 2 and 4 lie away from 0, beyond M
    assert margins["anchor"] > 2


def test_program_is_invariant_to_order_rotation_and_scale():
    lay = default_marker_layout()
    rules = marker_rules(lay)
    Q = lay.plane_coordinates()
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(0, 2 * np.pi)
        Rz = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        perm = rng.permutation(9)
        P = (Q @ Rz.T * rng.uniform(100, 2000) + rng.uniform(-50, 50, 2))[perm]
        roles, *_ = run_rule_program(P, rules)
        assert all(perm[roles[r]] == rules.roles[r] for r in PAPER_ROLES)


def test_program_fails_cleanly_without_nine_points():
    with pytest.raises(RuleFailure, match="needs 9"):
        run_rule_program(np.zeros((8, 2)))


def test_every_view_of_the_upper_hemisphere():
    """Azimuth x elevation x roll grid at two distances: every visible marker
    labelled correctly; the paper's program alone handles most views."""
    lay = default_marker_layout()
    rng = np.random.default_rng(1)
    methods = []
    for az, el, roll in GRID:
        for dist in (0.35, 0.7):
            pts, rows, _ = visible_points(lay, az, el, roll, dist, rng)
            res = identify_markers(pts, lay, EGO_IR)
            check(res, rows)
            methods.append(res.method)
            if len(rows) == 9:
                assert res.n_markers == 9
    assert methods.count("rules") / len(methods) > 0.85


def test_one_marker_missing():
    lay = default_marker_layout()
    rng = np.random.default_rng(2)
    for missing in range(9):
        for az, el, roll in GRID[::11]:
            pts, rows, _ = visible_points(lay, az, el, roll, rng.uniform(0.35, 0.7), rng)
            keep = rows != missing
            res = identify_markers(pts[keep], lay, EGO_IR)
            check(res, rows[keep])
            assert missing not in res.marker_index


def test_spurious_blob_is_left_unlabelled():
    lay = default_marker_layout()
    rng = np.random.default_rng(3)
    for az, el, roll in GRID[::5]:
        pts, rows, uv = visible_points(lay, az, el, roll, rng.uniform(0.35, 0.7), rng)
        while True:  # a spurious blob away from every marker's image
            s = rng.uniform(uv.min(0), uv.max(0))
            if np.min(np.linalg.norm(uv - s, axis=1)) > 8:
                break
        at = rng.integers(0, len(pts) + 1)
        allp = np.insert(pts, at, s, axis=0)
        truth = np.insert(rows, at, -1)
        res = identify_markers(allp, lay, EGO_IR)
        check(res, truth)
        assert at not in res.blob_index


def test_missing_and_spurious_together():
    lay = default_marker_layout()
    rng = np.random.default_rng(4)
    for az, el, roll in GRID[::9]:
        pts, rows, uv = visible_points(lay, az, el, roll, rng.uniform(0.35, 0.7), rng)
        drop = rng.choice(len(pts), 2, replace=False)
        keep = np.setdiff1d(np.arange(len(pts)), drop)
        s = uv.mean(axis=0) + rng.uniform(-5, 5, 2)
        if np.min(np.linalg.norm(uv - s, axis=1)) < 8:
            continue
        res = identify_markers(np.vstack([pts[keep], s]), lay, EGO_IR)
        check(res, np.append(rows[keep], -1))


def test_a_second_asymmetric_layout():
    """Nothing about the default layout is hard-coded: the roles are derived."""
    lay = second_layout()
    rules = derive_marker_rules(lay)
    assert rules is not None
    assert sorted(rules.roles) == sorted(PAPER_ROLES)
    assert rules.roles != marker_rules(default_marker_layout()).roles
    rng = np.random.default_rng(6)
    methods = []
    for az, el, roll in GRID[::2]:
        pts, rows, _ = visible_points(lay, az, el, roll, rng.uniform(0.35, 0.7), rng)
        res = identify_markers(pts, lay, EGO_IR)
        check(res, rows)
        assert set(res.ids) <= set("abcdefghi")
        methods.append(res.method)
    assert "rules" in methods
    # with a marker hidden (search)
    pts, rows, _ = visible_points(lay, 45, 60, 10, 0.5, rng)
    res = identify_markers(pts[1:], lay, EGO_IR)
    check(res, rows[1:])


def test_a_layout_without_the_papers_structure_uses_the_search():
    rng = np.random.default_rng(7)
    P = np.column_stack([rng.uniform(-0.15, 0.15, 7), rng.uniform(-0.1, 0.1, 7), np.full(7, -0.003)])
    lay = MarkerLayout(tuple(f"m{i}" for i in range(7)), P)
    assert derive_marker_rules(lay) is None
    for az, el, roll in GRID[::7]:
        pts, rows, _ = visible_points(lay, az, el, roll, 0.5, rng)
        res = identify_markers(pts, lay, EGO_IR)
        check(res, rows)
        assert res.method == "search"


def test_too_few_markers_are_rejected():
    lay = default_marker_layout()
    rng = np.random.default_rng(8)
    pts, rows, _ = visible_points(lay, 30, 60, 0, 0.5, rng)
    res = identify_markers(pts[:3], lay, EGO_IR)
    assert not res.ok and "fewer than min_markers" in res.reason and res.n_markers == 0
    res = identify_markers(np.zeros((0, 2)), lay, EGO_IR)
    assert not res.ok


def test_collinear_blobs_are_rejected():
    lay = default_marker_layout()
    pts = np.column_stack([np.linspace(20, 200, 6), np.full(6, 100.0)])
    res = identify_markers(pts, lay, EGO_IR)
    assert not res.ok and "convex" in res.reason


def test_symmetric_layout_is_ambiguous_not_guessed():
    """A square has four equally good labellings: the frame is rejected."""
    sq = MarkerLayout(("a", "b", "c", "d", "e"),
                      np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0], [0, 0, 0]]))
    rng = np.random.default_rng(9)
    for az, el, roll in [(0, 90, 0), (30, 90, 45)]:
        pts, rows, _ = visible_points(sq, az, el, roll, 0.5, rng, noise=0.0)
        res = identify_markers(pts, sq, EGO_IR)
        assert not res.ok and "ambiguous" in res.reason


def test_without_intrinsics_points_are_taken_as_ideal_pixels():
    lay = default_marker_layout()
    H = np.array([[900.0, 40, 160], [-30, 880, 140], [0.4, -0.2, 1]])
    Q = lay.plane_coordinates()
    Qh = np.column_stack([Q, np.ones(9)]) @ H.T
    pts = Qh[:, :2] / Qh[:, 2:]
    res = identify_markers(pts, lay)
    assert res.ok and np.array_equal(res.blob_index, res.marker_index) and res.residual_px < 1e-6
    assert np.allclose(fit_homography(Q, pts) / fit_homography(Q, pts)[2, 2], H / H[2, 2], atol=1e-6)


def test_result_fields():
    lay = default_marker_layout()
    rng = np.random.default_rng(10)
    pts, rows, _ = visible_points(lay, 200, 55, 30, 0.5, rng)
    res = identify_markers(pts, lay, EGO_IR, IdentificationConfig())
    assert res.ok and res.ids == tuple(lay.ids[m] for m in res.marker_index)
    assert np.allclose(res.points_px, pts[res.blob_index])
    assert 0 <= res.residual_px < 0.5
    d = res.as_dict()
    assert set(d) == set(res.ids)
