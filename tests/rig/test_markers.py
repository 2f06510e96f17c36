"""egopressure.rig.markers: the marker layout, its JSON form, the default design."""

import json

import numpy as np
import pytest

from egopressure.rig.markers import PAPER_MARKER_IDS, MarkerLayout, MarkerLayoutError, default_marker_layout
from egopressure.rig.pad import PAD_HEIGHT_M, PAD_WIDTH_M
from egopressure.tracking.marker_rules import PAPER_ROLES, derive_marker_rules


def test_default_layout_sits_on_the_frame_outside_the_sensing_area():
    lay = default_marker_layout()
    assert lay.ids == PAPER_MARKER_IDS and len(lay) == 9
    x, y, z = lay.positions.T
    assert np.all(np.abs(x) <= 0.16) and np.all(np.abs(y) <= 0.11)
    outside = (np.abs(x) > PAD_WIDTH_M / 2) | (np.abs(y) > PAD_HEIGHT_M / 2)
    assert outside.all()
    assert np.all(z < 0) and np.all(z > -0.01)  # a few mm above the pad (+z points down)
    assert lay.planarity_m() < 1e-12


def test_default_layout_follows_the_papers_algorithm():
    lay = default_marker_layout()
    P = lay.positions[:, :2]
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    d = np.sort(D[np.triu_indices(9, 1)])
    iM, i0 = lay.index("M"), lay.index("0")
    assert np.isclose(D[iM, i0], d[0]) and d[1] / d[0] >= 2.5  # M-0 the uniquely closest pair
    # 0, M, 2, 4 collinear, 2 closer to M than 4
    line = lay.positions[[lay.index(i) for i in ("0", "M", "2", "4")], :2]
    assert np.linalg.matrix_rank(line - line[0], tol=1e-9) == 1
    assert D[iM, lay.index("2")] < D[iM, lay.index("4")]
    # running the program on the layout itself gives every marker its own label
    rules = derive_marker_rules(lay)
    assert rules is not None
    assert {role: lay.ids[row] for role, row in rules.roles.items()} == {r: r for r in PAPER_ROLES}
    assert rules.margins["anchor"] >= 2.5


def test_plane_frame_is_the_pad_plane_oriented_into_the_pad():
    lay = default_marker_layout()
    origin, basis = lay.plane_frame()
    assert np.allclose(basis, [[1, 0, 0], [0, 1, 0]])
    assert np.allclose(np.cross(basis[0], basis[1]), [0, 0, 1])
    assert np.isclose(origin[2], lay.positions[0, 2])
    assert np.allclose(lay.plane_coordinates(), lay.positions[:, :2] - origin[:2])


def test_tilted_layout_plane_keeps_its_orientation():
    lay = default_marker_layout()
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xy", [20, -10], degrees=True).as_matrix()
    tilted = MarkerLayout(lay.ids, lay.positions @ R.T)
    _, basis = tilted.plane_frame()
    n = np.cross(basis[0], basis[1])
    assert n[2] > 0 and np.allclose(np.abs(n @ (R @ [0, 0, 1])), 1.0)
    # in-plane geometry is preserved (distances)
    P, Q = lay.plane_coordinates(), tilted.plane_coordinates()
    assert np.allclose(np.linalg.norm(P[:, None] - P[None], axis=-1), np.linalg.norm(Q[:, None] - Q[None], axis=-1))


def test_json_round_trip(tmp_path):
    lay = default_marker_layout()
    path = tmp_path / "markers.json"
    lay.save(path)
    d = json.loads(path.read_text())
    assert [m["id"] for m in d["markers"]] == list(lay.ids)
    assert MarkerLayout.load(path) == lay
    assert MarkerLayout.from_json(lay.to_json()) == lay
    assert hash(MarkerLayout.from_json(lay.to_json())) == hash(lay)


@pytest.mark.parametrize("bad, needle", [
    ({}, "'markers' is missing"),
    ({"markers": []}, "non-empty"),
    ({"markers": [{"id": "M"}]}, "markers[0] needs fields"),
    ({"markers": [{"id": "M", "position": [0, 0]}]}, "markers[0].position"),
    ({"markers": [{"id": "M", "position": [0, 0, 0]}, {"id": "M", "position": [1, 0, 0]}]}, "unique"),
])
def test_from_json_errors_name_the_file_and_field(bad, needle):
    with pytest.raises(MarkerLayoutError) as e:
        MarkerLayout.from_json(bad, "rig/markers.json")
    assert "rig/markers.json" in str(e.value) and needle in str(e.value)


def test_load_missing_file(tmp_path):
    with pytest.raises(MarkerLayoutError, match="does not exist"):
        MarkerLayout.load(tmp_path / "nope.json")


def test_layout_validation_and_lookup():
    with pytest.raises(MarkerLayoutError, match=r"\(N, 3\)"):
        MarkerLayout(("a",), np.zeros((1, 2)))
    with pytest.raises(MarkerLayoutError, match="ids but"):
        MarkerLayout(("a", "b"), np.zeros((1, 3)))
    with pytest.raises(MarkerLayoutError, match="finite"):
        MarkerLayout(("a",), np.array([[np.nan, 0, 0]]))
    lay = default_marker_layout()
    assert np.allclose(lay.position("L"), lay.positions[lay.index("L")])
    with pytest.raises(KeyError, match="no marker 'X'"):
        lay.index("X")
    sub = lay.subset(["R", "M"])
    assert sub.ids == ("R", "M") and np.allclose(sub.positions[1], lay.position("M"))
    assert not lay.positions.flags.writeable
