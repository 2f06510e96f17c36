"""egopressure.hand.mesh: topology helpers, normals (with gradcheck), volume, self-intersection."""

import numpy as np
import pytest
import torch

from egopressure.hand import mesh

TETRA_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
TETRA_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def _grid(n=4):
    """A flat (n x n)-vertex square in z = 0, normals +z."""
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    return v, np.array(f)


def test_edges_and_manifoldness_of_a_tetrahedron():
    e = mesh.unique_edges(TETRA_F)
    assert e.shape == (6, 2) and np.all(e[:, 0] < e[:, 1])
    _, counts = mesh.edge_face_counts(TETRA_F)
    assert np.all(counts == 2)
    assert mesh.is_edge_manifold(TETRA_F) and len(mesh.boundary_edges(TETRA_F)) == 0
    assert mesh.signed_volume(TETRA_V, TETRA_F) == pytest.approx(1 / 6)
    assert mesh.signed_volume(TETRA_V, TETRA_F[:, ::-1]) == pytest.approx(-1 / 6)
    # One flipped face breaks the consistent orientation.
    bad = TETRA_F.copy()
    bad[0] = bad[0, ::-1]
    assert not mesh.is_edge_manifold(bad)


def test_boundary_loop_of_a_square_and_capping():
    v, f = _grid(4)
    loops = mesh.boundary_loops(f)
    assert len(loops) == 1 and len(loops[0]) == 12
    # The loop runs along the boundary half-edges (counter-clockwise seen from +z).
    p = v[loops[0]]
    area = 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
    assert area == pytest.approx(9.0)
    cv, cf = mesh.cap_boundary_loops(v, f)
    assert len(mesh.boundary_edges(cf)) == 0 and mesh.is_edge_manifold(cf)
    adj = mesh.vertex_adjacency(f, len(v))
    assert sorted(adj[0].tolist()) == [1, 4, 5]


def test_normals_match_the_geometry_and_are_differentiable():
    v, f = _grid(4)
    n = mesh.vertex_normals(v, f)
    np.testing.assert_allclose(n, np.tile([0, 0, 1.0], (16, 1)), atol=1e-12)
    fn = mesh.face_normals(v, f)
    np.testing.assert_allclose(fn, np.tile([0, 0, 1.0], (len(f), 1)), atol=1e-12)
    # A sphere-like tetrahedron: vertex normals point away from the centroid.
    vt = torch.as_tensor(TETRA_V, dtype=torch.float64)
    nt = mesh.vertex_normals(vt, torch.as_tensor(TETRA_F))
    assert torch.all(((vt - vt.mean(0)) * nt).sum(-1) > 0)
    # Batched and differentiable.
    rng = np.random.default_rng(0)
    x = torch.as_tensor(TETRA_V[None] + 0.05 * rng.normal(size=(2, 4, 3)), dtype=torch.float64).requires_grad_(True)
    faces = torch.as_tensor(TETRA_F)
    assert mesh.vertex_normals(x, faces).shape == (2, 4, 3)
    assert torch.autograd.gradcheck(lambda y: mesh.vertex_normals(y, faces), (x,))


def test_self_intersection_finds_crossing_triangles_only():
    # Two triangles crossing each other, one far away, one sharing a vertex.
    v = np.array([
        [0, 0, 0], [2, 0, 0], [0, 2, 0],            # 0: in z = 0
        [0.5, 0.5, -1], [0.5, 0.5, 1], [1.5, 1.5, 0.0 + 1e-3],  # 1: pierces 0
        [5, 5, 5], [6, 5, 5], [5, 6, 5],            # 2: far away
    ], dtype=np.float64)
    f = np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8], [0, 4, 6]])  # 3 shares vertices with 0, 1, 2
    pairs = mesh.self_intersections(v, f)
    assert pairs.tolist() == [[0, 1]]
    assert mesh.has_self_intersections(v, f)
    # Moving the piercing triangle aside removes the hit.
    v2 = v.copy()
    v2[3:6, 0] += 3.0
    assert len(mesh.self_intersections(v2, f[:3])) == 0


def test_self_intersection_on_a_folded_strip():
    v, f = _grid(6)
    assert len(mesh.self_intersections(v, f)) == 0
    folded = v.copy()
    # Fold the last columns back through the sheet.
    cols = folded[:, 0] >= 3
    folded[cols, 0] = 6.0 - folded[cols, 0] - 1.37  # off the sheet's grid lines: no degenerate touching
    folded[cols, 2] = np.where(folded[cols, 1] > 2, 0.5, -0.4)
    assert len(mesh.self_intersections(folded, f)) > 0


def test_laplacian_smoothing_preserves_row_sums():
    v, f = _grid(5)
    rng = np.random.default_rng(0)
    w = rng.random((25, 3))
    w /= w.sum(axis=1, keepdims=True)
    s = mesh.mesh_graph_laplacian_smooth(w, f, iterations=5)
    np.testing.assert_allclose(s.sum(axis=1), 1.0)
    assert s.std(axis=0).max() < w.std(axis=0).max()
