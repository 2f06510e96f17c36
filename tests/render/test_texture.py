"""Bilinear UV texture sampling against torch's grid_sample, and its gradients."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from egopressure.render import sample_texture_bilinear
from egopressure.render.texture import interpolate_face_values


def _grid_sample_reference(texture, uv, batch_index):
    """grid_sample with align_corners=False: pixel centres at (j + 0.5) / W, as
    our texel centres; v is flipped (texture row 0 is v = 1)."""
    grid = torch.stack([uv[:, 0] * 2 - 1, (1 - uv[:, 1]) * 2 - 1], -1)  # (Q, 2), y down
    out = F.grid_sample(texture[batch_index], grid[:, None, None, :], mode="bilinear", padding_mode="border",
                        align_corners=False)  # (Q, C, 1, 1)
    return out[:, :, 0, 0]


def test_matches_grid_sample():
    g = torch.Generator().manual_seed(0)
    texture = torch.rand(3, 4, 9, 13, generator=g, dtype=torch.float64)
    uv = torch.rand(500, 2, generator=g, dtype=torch.float64) * 1.2 - 0.1  # some outside [0, 1]
    b = torch.randint(0, 3, (500,), generator=g)
    ours = sample_texture_bilinear(texture, uv, b)
    ref = _grid_sample_reference(texture, uv, b)
    assert torch.allclose(ours, ref, atol=1e-12)


def test_texel_centres_and_orientation():
    texture = torch.arange(12, dtype=torch.float64).reshape(1, 1, 3, 4)  # rows top -> bottom
    # Centre of texel (row 0, col 3) is u = 3.5 / 4, v = 1 - 0.5 / 3 (row 0 is the top).
    uv = torch.tensor([[3.5 / 4, 1 - 0.5 / 3], [0.5 / 4, 0.5 / 3]], dtype=torch.float64)
    assert torch.equal(sample_texture_bilinear(texture, uv)[:, 0], torch.tensor([3.0, 8.0], dtype=torch.float64))
    # Half-way between two texel centres.
    mid = torch.tensor([[2.0 / 4, 1 - 0.5 / 3]], dtype=torch.float64)
    assert sample_texture_bilinear(texture, mid).item() == pytest.approx(1.5)
    # Outside [0, 1] the border texel is repeated.
    far = torch.tensor([[-3.0, 5.0]], dtype=torch.float64)
    assert sample_texture_bilinear(texture, far).item() == 0.0


def test_single_texel_and_single_row_textures():
    one = torch.full((1, 2, 1, 1), 4.0)
    assert torch.equal(sample_texture_bilinear(one, torch.rand(5, 2)), torch.full((5, 2), 4.0))
    row = torch.tensor([[[[0.0, 1.0]]]])
    assert sample_texture_bilinear(row, torch.tensor([[0.5, 0.3]])).item() == pytest.approx(0.5)


def test_gradcheck_texture_and_uv():
    g = torch.Generator().manual_seed(1)
    texture = torch.rand(2, 2, 4, 5, generator=g, dtype=torch.float64, requires_grad=True)
    uv = (torch.rand(7, 2, generator=g, dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
    b = torch.tensor([0, 1, 1, 0, 1, 0, 0])
    assert torch.autograd.gradcheck(lambda t, u: sample_texture_bilinear(t, u, b), (texture, uv), eps=1e-6,
                                    atol=1e-6)


def test_bad_shapes():
    with pytest.raises(ValueError, match="texture"):
        sample_texture_bilinear(torch.zeros(4, 4, 3), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="uv"):
        sample_texture_bilinear(torch.zeros(1, 3, 4, 4), torch.zeros(2, 3))


def test_interpolate_face_values():
    vals = torch.arange(18, dtype=torch.float64).reshape(2, 3, 3)
    bary = torch.tensor([[1.0, 0, 0], [0.2, 0.3, 0.5]], dtype=torch.float64)
    out = interpolate_face_values(vals, bary)
    assert torch.allclose(out[0], vals[0, 0])
    assert torch.allclose(out[1], 0.2 * vals[1, 0] + 0.3 * vals[1, 1] + 0.5 * vals[1, 2])
