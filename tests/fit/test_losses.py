"""Loss terms (egopressure.fit.losses): known values, shapes, errors and gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from egopressure.fit.losses import (MeshTopology, appearance_loss, arap_loss, contact_depth_loss,
                                    depth_volumetric_iou_loss, laplacian_loss, mask_iou_loss, normal_consistency_loss,
                                    offset_loss, pressure_mse_loss, temporal_continuity_loss)

D = torch.float64


def _square(h, w, r0, r1, c0, c1):
    m = torch.zeros(h, w, dtype=D)
    m[r0:r1, c0:c1] = 1.0
    return m


# -- L_M ------------------------------------------------------------------------------


def test_mask_iou_known_values():
    a = _square(8, 8, 0, 4, 0, 4)  # 16 px
    b = _square(8, 8, 0, 4, 2, 6)  # 16 px, 8 shared
    out = mask_iou_loss(torch.stack([a, a, a]), torch.stack([a, b, torch.zeros_like(a)]))
    assert out.shape == (3,)
    assert torch.allclose(out, torch.tensor([0.0, 1 - 8 / 24, 1.0], dtype=D))
    # soft values: IoU = sum(r t) / sum(r + t - r t)
    r = torch.full((2, 2), 0.5, dtype=D)
    t = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=D)
    assert torch.isclose(mask_iou_loss(r, t), torch.tensor(1 - 1.0 / 3.0, dtype=D))
    # both empty: 0
    z = torch.zeros(4, 4, dtype=D)
    assert mask_iou_loss(z, z).item() == 0.0


def test_mask_iou_gradient():
    torch.manual_seed(0)
    r = torch.rand(2, 5, 5, dtype=D, requires_grad=True)
    t = (torch.rand(2, 5, 5, dtype=D) > 0.5).to(D)
    assert torch.autograd.gradcheck(lambda x: mask_iou_loss(x, t), (r,))
    # more rendered coverage where the target is 1 lowers the loss
    mask_iou_loss(r, t).sum().backward()
    assert (r.grad[t > 0] < 0).all() and (r.grad[t == 0] > 0).all()


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="same shape"):
        mask_iou_loss(torch.zeros(4, 4), torch.zeros(4, 5))
    with pytest.raises(ValueError, match="same shape"):
        depth_volumetric_iou_loss(torch.zeros(4, 4), torch.zeros(5, 4))


# -- L_D, L_A -----------------------------------------------------------------------


def test_depth_volumetric_iou_known_values():
    t = torch.tensor([[0.5, 0.5], [0.0, 0.0]], dtype=D)
    r = torch.tensor([[0.4, 0.6], [0.1, 0.0]], dtype=D)
    # min: 0.4 + 0.5 = 0.9; max: 0.5 + 0.6 + 0.1 = 1.2
    assert torch.isclose(depth_volumetric_iou_loss(r, t), torch.tensor(1 - 0.9 / 1.2, dtype=D))
    # pixels outside `valid` do not count (a depth hole inside the mask)
    valid = torch.tensor([[True, False], [True, True]])
    assert torch.isclose(depth_volumetric_iou_loss(r, t, valid), torch.tensor(1 - 0.4 / 0.6, dtype=D))
    assert depth_volumetric_iou_loss(t, t).item() == 0.0
    assert depth_volumetric_iou_loss(torch.zeros(2, 2), torch.zeros(2, 2)).item() == 0.0


def test_depth_volumetric_iou_gradient():
    torch.manual_seed(1)
    r = (torch.rand(2, 4, 4, dtype=D) * 0.5 + 0.3).requires_grad_(True)
    t = torch.rand(2, 4, 4, dtype=D) * 0.5 + 0.31
    assert torch.autograd.gradcheck(lambda x: depth_volumetric_iou_loss(x, t), (r,))


def test_appearance_loss():
    r = torch.zeros(2, 3, 4, 4, 3, dtype=D)
    t = torch.full((2, 3, 4, 4, 3), 0.5, dtype=D)
    out = appearance_loss(r, t)
    assert out.shape == (2, 3) and torch.allclose(out, torch.full((2, 3), 0.25, dtype=D))


# -- L_temp -------------------------------------------------------------------------


def _track(f, accel_m):
    """(len(f), 2, 3) joints moving with constant acceleration `accel_m` (m / frame^2) along x."""
    f = np.asarray(f, np.float64)
    x = 0.5 * accel_m * f**2 + 0.01 * f
    j = np.zeros((len(f), 2, 3))
    j[:, 0, 0] = x
    j[:, 1, 0] = x + 0.02
    return torch.as_tensor(j)


def test_temporal_continuity_known_value():
    # constant velocity: ~0 (the sqrt epsilon)
    assert temporal_continuity_loss(_track(range(6), 0.0)).item() < 1e-3
    # constant acceleration a (m/frame^2) on 2 joints: || (a, 0, 0, a, 0, 0) || mm = sqrt(2) a 1000
    a = 0.002
    got = temporal_continuity_loss(_track(range(6), a)).item()
    assert got == pytest.approx(np.sqrt(2) * a * 1000, rel=1e-6)
    assert temporal_continuity_loss(_track(range(2), a)).item() == 0.0


def test_temporal_continuity_context_and_gaps():
    a = 0.002
    full = _track(range(8), a)
    # context frames join the batch: same value as the whole run
    ctx = temporal_continuity_loss(full[2:], full[:2], frames=np.arange(2, 8), context_frames=[0, 1])
    assert ctx.item() == pytest.approx(temporal_continuity_loss(full).item(), rel=1e-9)
    # a strided subset: no consecutive triplet at max_gap 1 -> no term
    strided = _track([0, 2, 4, 6], a)
    assert temporal_continuity_loss(strided, frames=[0, 2, 4, 6]).item() == 0.0
    # with a larger max gap the uneven second difference still measures a per frame^2
    got = temporal_continuity_loss(_track([0, 1, 3, 4, 6], a), frames=[0, 1, 3, 4, 6], max_gap=2).item()
    assert got == pytest.approx(np.sqrt(2) * a * 1000, rel=1e-6)
    # a gap breaks the chain: only the triplets inside runs of consecutive frames count
    run = temporal_continuity_loss(_track([0, 1, 2, 10, 11, 12], a), frames=[0, 1, 2, 10, 11, 12]).item()
    assert run == pytest.approx(np.sqrt(2) * a * 1000, rel=1e-6)


def test_temporal_continuity_errors_and_gradient():
    with pytest.raises(ValueError, match=r"\(B, J, 3\)"):
        temporal_continuity_loss(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="increase"):
        temporal_continuity_loss(torch.zeros(3, 2, 3), frames=[0, 2, 1])
    with pytest.raises(ValueError, match="frame indices"):
        temporal_continuity_loss(torch.zeros(3, 2, 3), frames=[0, 1])
    torch.manual_seed(2)
    j = torch.rand(5, 3, 3, dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: temporal_continuity_loss(x, frames=[0, 1, 2, 4, 5], max_gap=2), (j,))


# -- geometry and the virtual render -----------------------------------------------------


def _tetra():
    v = torch.tensor([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]], dtype=D)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def test_geometry_losses_known_values():
    v, f = _tetra()
    topo = MeshTopology.from_faces(f, 4)
    assert len(topo.edges) == 6 and len(topo.face_pairs) == 6
    vb = v[None]
    assert arap_loss(vb, vb, topo.edges).item() == 0.0
    # scaling by 1.1 stretches every edge by 10 %
    lengths = (v[topo.edges[:, 0]] - v[topo.edges[:, 1]]).norm(dim=-1)
    assert arap_loss(vb * 1.1, vb, topo.edges).item() == pytest.approx(0.1 * lengths.mean().item() * 1000, rel=1e-9)
    assert laplacian_loss(vb, topo, vb).item() < 1e-3
    assert laplacian_loss(vb * 2, topo, vb).item() > 1.0
    assert normal_consistency_loss(vb, torch.as_tensor(f), topo.face_pairs).item() > 0
    disp = torch.full((1, 4), 0.002, dtype=D)
    assert offset_loss(disp).item() == pytest.approx(4.0)
    with pytest.raises(ValueError):
        arap_loss(vb, vb[:, :3], topo.edges)


def test_normal_consistency_plane_is_zero():
    v = torch.tensor([[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]], dtype=D)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    topo = MeshTopology.from_faces(f, 4)
    assert normal_consistency_loss(v, torch.as_tensor(f), topo.face_pairs).item() == pytest.approx(0.0, abs=1e-12)


def test_pressure_and_contact_losses():
    r = torch.zeros(1, 2, 2, dtype=D)
    m = torch.ones(1, 2, 2, dtype=D)
    assert pressure_mse_loss(r, m).item() == 1.0
    depth = torch.full((1, 2, 2), 0.003, dtype=D)
    covered = torch.tensor([[[True, True], [False, False]]])
    contact = torch.tensor([[[True, False], [True, False]]])
    # one contact cell covered (3 mm), two contact cells: mean 1.5 mm
    assert contact_depth_loss(depth, covered, contact).item() == pytest.approx(1.5)
    assert contact_depth_loss(depth, covered, torch.zeros_like(contact)).item() == 0.0
