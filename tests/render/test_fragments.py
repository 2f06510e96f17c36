"""Fragments helpers: the hard z-buffer slot and masking."""

from __future__ import annotations

import torch

from egopressure.render import Fragments


def _frags() -> Fragments:
    # One pixel row of three pixels, K = 3.
    p2f = torch.tensor([[[[[5, 7, -1], [2, -1, -1], [-1, -1, -1]]]]])
    inside = torch.tensor([[[[[False, True, False], [True, False, False], [False, False, False]]]]])
    zbuf = torch.tensor([[[[[0.4, 0.5, -1], [0.3, -1, -1], [-1, -1, -1]]]]])
    return Fragments(p2f, zbuf, torch.rand(*p2f.shape, 3), torch.where(inside, -1.0, 2.0), inside, 0.5)


def test_nearest_inside_and_shape_helpers():
    f = _frags()
    first, covered = f.nearest_inside()
    assert first.tolist() == [[[[1, 0, 0]]]] and covered.tolist() == [[[[True, True, False]]]]
    assert f.image_size == (1, 3) and f.faces_per_pixel == 3
    assert f.valid.sum() == 3


def test_masked_empties_slots():
    f = _frags()
    m = f.masked(torch.tensor([[[[[True, False, True], [False, True, True], [True, True, True]]]]]))
    assert m.pix_to_face.tolist() == [[[[[5, -1, -1], [-1, -1, -1], [-1, -1, -1]]]]]
    assert (m.zbuf[~m.valid] == -1).all() and (m.bary_coords[~m.valid] == -1).all()
    assert not m.inside.any() and m.blur_sigma == 0.5
    first, covered = m.nearest_inside()
    assert not covered.any()
