import numpy as np
import pytest
import torch

from egopressure.hand.uv import (
    UVLayout,
    UVScatter,
    rasterize_uv_layout,
    synthetic_uv_layout,
    texel_centers_uv,
)


def _seam_layout():
    """A unit square of 4 vertices, 2 triangles, with a UV seam: the diagonal's
    vertices get different uvs in the two faces (6 uv coords)."""
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0.05, 0.05], [0.45, 0.05], [0.45, 0.45],   # face 0 on the left half
                   [0.55, 0.05], [0.95, 0.45], [0.55, 0.45]])  # face 1 on the right half
    uv_faces = np.array([[0, 1, 2], [3, 4, 5]])
    return UVLayout(uv, uv_faces, faces, 4)


def test_constant_feature_gives_constant_map_on_valid_texels():
    layout = synthetic_uv_layout()
    scatter = UVScatter(layout, size=64)
    feat = torch.full((2, 778, 3), 0.0)
    feat[..., 0], feat[..., 1], feat[..., 2] = 1.0, -2.0, 7.5
    out = scatter(feat)
    assert out.shape == (2, 3, 64, 64)
    v = scatter.valid_texels
    assert 0.8 < v.float().mean() < 1.0
    for c, value in enumerate([1.0, -2.0, 7.5]):
        assert torch.allclose(out[:, c][:, v], torch.tensor(value), atol=1e-5)
        assert (out[:, c][:, ~v] == 0).all()


def test_uv_feature_reproduces_texel_coordinates():
    layout = synthetic_uv_layout()
    for v_origin in ("bottom", "top"):
        scatter = UVScatter(layout, size=96, v_origin=v_origin)
        feat = torch.tensor(layout.uv_coords, dtype=torch.float32)[None]
        out = scatter(feat)[0].permute(1, 2, 0)  # (S, S, 2)
        centers = torch.from_numpy(texel_centers_uv(96, v_origin)).float()
        v = scatter.valid_texels
        assert (out[v] - centers[v]).abs().max() < 1e-5  # linear data: exact up to float error


def test_v_origin_bottom_flips_rows():
    texel_face, _, valid = rasterize_uv_layout(_seam_layout(), size=20, v_origin="bottom")
    # uv v in [0.05, 0.45] is the lower half of the map -> rows >= 10 with v up
    rows = np.nonzero(valid)[0]
    assert rows.min() >= 10
    texel_face_top, _, valid_top = rasterize_uv_layout(_seam_layout(), size=20, v_origin="top")
    assert np.nonzero(valid_top)[0].max() < 10


def test_seam_layout_maps_faces_to_mesh_vertices():
    layout = _seam_layout()
    scatter = UVScatter(layout, size=40)
    feat = torch.tensor([[[1.0], [2.0], [3.0], [4.0]]])  # per vertex
    out = scatter(feat)[0, 0]
    face, bary, valid = rasterize_uv_layout(layout, size=40)
    assert set(np.unique(face[valid])) == {0, 1}
    for f, corners in ((0, [0, 1, 2]), (1, [0, 2, 3])):
        sel = face == f
        expect = (bary[sel] * np.array([1.0, 2.0, 3.0, 4.0])[corners]).sum(-1)
        np.testing.assert_allclose(out.numpy()[sel], expect, rtol=1e-5)


def test_gradients_reach_vertex_features():
    scatter = UVScatter(synthetic_uv_layout(), size=32)
    feat = torch.randn(1, 778, 4, requires_grad=True)
    scatter(feat).sum().backward()
    assert feat.grad is not None and (feat.grad != 0).any()
    # the gradient of the sum is each vertex's total barycentric weight
    w = torch.zeros(778)
    w.index_add_(0, scatter.texel_vertices.flatten(), scatter.texel_weights.flatten())
    assert torch.allclose(feat.grad[0, :, 0], w, atol=1e-5)


def test_bad_input():
    with pytest.raises(ValueError, match="uv_faces"):
        UVLayout(np.zeros((3, 2)), np.array([[0, 1, 5]]), np.array([[0, 1, 2]]), 3)
    with pytest.raises(ValueError, match="vertex_features"):
        UVScatter(synthetic_uv_layout(), size=16)(torch.zeros(1, 777, 2))
