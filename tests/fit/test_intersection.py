"""Mesh intersection loss (egopressure.fit.intersection): detection on a
constructed self-intersecting mesh, the conical penalty's values and its
gradient, the pad collision box and the part filter."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egopressure.fit.intersection import (PartFilter, conical_penalty, detect_collisions, mesh_intersection_loss,
                                          pad_collision_loss)

D = torch.float64


def _tetra(centre, size):
    """A closed tetrahedron (4, 3) metres with outward faces (4, 3)."""
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64) * size + np.asarray(centre)
    f = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    c = v.mean(0)
    for i, (a, b, d) in enumerate(f):
        n = np.cross(v[b] - v[a], v[d] - v[a])
        if np.dot(n, v[[a, b, d]].mean(0) - c) < 0:
            f[i] = [a, d, b]
    return v, f


def _two_tetras(offset):
    """One mesh of two tetrahedra (5 mm), the second shifted by `offset` metres."""
    va, fa = _tetra([0, 0, 0], 0.005)
    vb, fb = _tetra(offset, 0.005)
    return np.concatenate([va, vb]), np.concatenate([fa, fb + 4])


def test_detects_intersecting_parts_of_one_mesh():
    verts, faces = _two_tetras([0.004, 0.001, 0.0])
    col = detect_collisions(torch.as_tensor(verts[None]), faces)
    assert col.ndim == 2 and col.shape[1] == 3 and len(col) > 0
    assert (col[:, 0] == 0).all()
    # every pair is one face of each tetrahedron
    assert ((col[:, 1] < 4) != (col[:, 2] < 4)).all()
    # apart: nothing
    verts2, _ = _two_tetras([0.03, 0.0, 0.0])
    assert len(detect_collisions(torch.as_tensor(verts2[None]), faces)) == 0
    # batched: frame ids follow the batch
    both = torch.as_tensor(np.stack([verts2, verts]))
    col2 = detect_collisions(both, faces)
    assert len(col2) == len(col) and (col2[:, 0] == 1).all()


def test_intersection_loss_pushes_parts_apart():
    verts, faces = _two_tetras([0.004, 0.001, 0.0])
    v = torch.as_tensor(verts[None]).clone().requires_grad_(True)
    ft = torch.as_tensor(faces)
    col = detect_collisions(v, faces)
    loss = mesh_intersection_loss(v, ft, col, sigma_mm=0.5)
    assert loss.shape == (1,) and loss.item() > 0
    loss.sum().backward()
    g = v.grad[0]
    assert torch.isfinite(g).all()
    # descending the gradient separates the two parts (their centres move apart along x)
    assert (g[:4, 0].sum() > 0) and (g[4:, 0].sum() < 0)
    with torch.no_grad():
        lr = 1e-6 / g.abs().max()
        step = v - lr * v.grad
    assert mesh_intersection_loss(step, ft, col).item() < loss.item()
    # no collisions: zero
    assert mesh_intersection_loss(v, ft, torch.zeros((0, 3), dtype=torch.long)).item() == 0.0


def test_conical_penalty_values():
    # receiver: an equilateral-ish triangle in z = 0, normal +z (outward), circumcentre at the origin
    c = torch.zeros(1, 3, dtype=D)
    n = torch.tensor([[0, 0, 1.0]], dtype=D)
    r = torch.tensor([0.002], dtype=D)  # 2 mm
    s = 0.5
    pts = torch.tensor([[[0, 0, -0.0003],  # 0.3 mm deep on the axis: phi = x^2 / (2 s)
                         [0, 0, -0.002],  # 2 mm deep: phi = x - s / 2
                         [0, 0, 0.001],  # outside (above the surface)
                         [0.01, 0, -0.0003]]], dtype=D)  # beyond the cone's radius
    p = conical_penalty(pts, c, r, n, s, 2.0)[0]
    assert p[0].item() == pytest.approx((0.3**2 / (2 * s)) ** 2)
    assert p[1].item() == pytest.approx((2.0 - s / 2) ** 2)
    assert p[2].item() == 0.0 and p[3].item() == 0.0
    # off the axis the cost falls with (1 - a)^2
    off = torch.tensor([[[0.001, 0, -0.002]]], dtype=D)
    cone_r = 2.0 * (1 + 2.0 / (2.0 * 2.0))
    want = ((1 - 1.0 / cone_r) * (2.0 - s / 2)) ** 2
    assert conical_penalty(off, c, r, n, s, 2.0)[0, 0].item() == pytest.approx(want)


def test_pad_collision_loss():
    box = ((-0.1, -0.1, 0.0), (0.1, 0.1, 0.0065))
    v = torch.tensor([[[0.0, 0.0, 0.005],  # 5 mm below the top: 1 mm beyond a 4 mm tolerance
                       [0.0, 0.0, -0.01],  # above the pad
                       [0.5, 0.0, 0.003]]], dtype=D)  # beside the box
    assert pad_collision_loss(v, box, 4.0).item() == pytest.approx(1.0)
    assert pad_collision_loss(v, box, 0.0).item() == pytest.approx(25.0)
    v.requires_grad_(True)
    pad_collision_loss(v, box, 0.0).sum().backward()
    assert v.grad[0, 0, 2].item() > 0 and v.grad[0, 1].abs().sum().item() == 0.0


def test_part_filter_on_the_hand():
    from egopressure.hand.synthetic import synthetic_hand

    model = synthetic_hand("right")
    pf = PartFilter(model)
    faces = np.asarray(model.faces)
    assert pf.part.shape == (len(faces),)
    parents = np.asarray(model.parents)
    child = int(np.flatnonzero(parents > 0)[0])
    fa = int(np.flatnonzero(pf.part == child)[0])
    fb = int(np.flatnonzero(pf.part == parents[child])[0])
    others = np.flatnonzero((pf.part != child) & (pf.part != parents[child]) & (parents[pf.part] != child)
                            & (pf.part != parents[parents[child]]))
    far = [f for f in others if parents[pf.part[f]] != pf.part[fa] and not pf.ignore[pf.part[fa], pf.part[f]]]
    keep = pf.keep(np.array([[fa, fb], [fa, far[0]]]))
    assert keep.tolist() == [False, True]
    # the rest pose has no colliding pairs once adjacent parts are skipped
    from egopressure.hand import HandLayer

    with torch.no_grad():
        out = HandLayer(model)(torch.zeros(1, 10), full_pose=torch.zeros(1, 48))
    assert len(detect_collisions(out.vertices, faces, pf)) == 0


def test_intersection_penalty_on_the_hand_zero_at_rest_positive_for_a_folded_finger():
    """L_insec of the hand mesh itself: no colliding pairs (penalty 0) in the flat rest pose; the
    index finger folded through the palm (MCP 2.2 rad, PIP / DIP 1.5 rad about the same axis)
    collides with the hand and is penalised."""
    from egopressure.hand import HandLayer
    from egopressure.hand.synthetic import synthetic_hand

    model = synthetic_hand("right")
    pf = PartFilter(model)
    faces = np.asarray(model.faces)
    ft = torch.as_tensor(faces.copy())
    layer = HandLayer(model)
    rest = torch.zeros(1, 48, dtype=torch.float64)
    folded = rest.clone()
    folded[0, 3 * 1 + 2], folded[0, 3 * 2 + 2], folded[0, 3 * 3 + 2] = 2.2, 1.5, 1.5  # joints 1-3: the index chain
    with torch.no_grad():
        v = layer(torch.zeros(2, 10, dtype=torch.float64), full_pose=torch.cat([rest, folded])).vertices
    col = detect_collisions(v, faces, pf)
    loss = mesh_intersection_loss(v, ft, col, sigma_mm=0.5)
    assert len(col) > 0 and (col[:, 0] == 1).all(), "only the folded hand collides"
    assert loss[0].item() == 0.0 and loss[1].item() > 10.0, loss


def test_part_box_prefilter_finds_every_pair_the_full_broad_phase_finds():
    """`detect_collisions` with a part filter tests only the faces in overlaps of part boxes
    (`PartFilter.candidates`); on random articulations, many with fingers through each other, it
    reports exactly the kept pairs of the full all-faces broad phase."""
    from egopressure.hand import HandLayer
    from egopressure.hand.mesh import self_intersections
    from egopressure.hand.synthetic import synthetic_hand

    model = synthetic_hand("right")
    pf = PartFilter(model)
    faces = np.asarray(model.faces)
    rng = np.random.default_rng(3)
    pose = torch.zeros(24, 48, dtype=torch.float64)
    pose[:, 3:] = torch.as_tensor(rng.normal(0.0, 0.8, (24, 45)))
    with torch.no_grad():
        v = HandLayer(model)(torch.zeros(24, 10, dtype=torch.float64), full_pose=pose).vertices
    col = detect_collisions(v, faces, pf).numpy()
    n_colliding = 0
    for b in range(len(v)):
        full = self_intersections(v[b].numpy(), faces)
        full = full[pf.keep(full)]
        got = col[col[:, 0] == b, 1:]
        assert sorted(map(tuple, got)) == sorted(map(tuple, full)), b
        n_colliding += len(full) > 0
    assert n_colliding >= 5, "the random poses must exercise colliding meshes"
