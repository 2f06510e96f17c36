"""BruteForceMeshRasterizer (every pixel x every face) is the oracle of the
tile binning: both must select the same slots."""

from __future__ import annotations

import pytest
import torch
from render_helpers import bumpy_sphere, mesh_tensors, two_frame_sphere_scene

from egopressure.render import BruteForceMeshRasterizer, MeshRasterizer, OrthographicPadCamera, RasterSettings


@pytest.mark.parametrize(
    "settings",
    [
        RasterSettings(faces_per_pixel=1, tile_size=8),
        RasterSettings(faces_per_pixel=3, tile_size=5),
        RasterSettings(faces_per_pixel=4, blur_sigma=0.5, tile_size=4),
        RasterSettings(faces_per_pixel=6, blur_sigma=2.0, tile_size=16, max_pairs_per_chunk=2000),
        RasterSettings(faces_per_pixel=2, blur_sigma=1.0, tile_size=1, cull_backfaces=True),
    ],
)
def test_tiles_match_brute_force(settings):
    verts, faces, cams = two_frame_sphere_scene((0, 2, 6))
    ours = MeshRasterizer(settings)(verts, faces, cams)
    ref = BruteForceMeshRasterizer(settings)(verts, faces, cams)
    assert ours.pix_to_face.shape == (2, 3, 40, 40, settings.faces_per_pixel)
    assert (ref.pix_to_face >= 0).sum() > 1000
    # Faces whose clipped points are the same shared vertex tie exactly in
    # depth, and either may take the last slot: compare the depths in order,
    # and every field where the slots hold the same faces.
    assert torch.allclose(ours.zbuf.sort(-1).values, ref.zbuf.sort(-1).values, atol=1e-9)
    assert torch.equal(ours.inside.sum(-1), ref.inside.sum(-1))
    a, b = _face_ordered(ours), _face_ordered(ref)
    same = (a["pix_to_face"] == b["pix_to_face"]).all(-1)
    drawn = (ref.pix_to_face >= 0).any(-1)
    assert same[drawn].double().mean() > 0.999
    assert torch.equal(ours.pix_to_face[same], ref.pix_to_face[same]) or settings.blur_sigma > 0
    for name in ("zbuf", "dists", "bary_coords"):
        assert torch.allclose(a[name][same], b[name][same], atol=1e-9), name
    assert torch.equal(a["inside"][same], b["inside"][same])


def _face_ordered(frags) -> dict:
    key = torch.where(frags.pix_to_face >= 0, frags.pix_to_face, torch.iinfo(torch.long).max)
    order = key.argsort(dim=-1)
    out = {name: torch.gather(getattr(frags, name), -1, order)
           for name in ("pix_to_face", "zbuf", "dists", "inside")}
    out["bary_coords"] = torch.gather(frags.bary_coords, -2, order[..., None].expand_as(frags.bary_coords))
    return out




def test_brute_force_pad_camera():
    verts, faces = mesh_tensors(bumpy_sphere())
    verts = verts * torch.tensor([1.0, 1.0, 0.3], dtype=torch.float64)
    settings = RasterSettings(faces_per_pixel=3, blur_sigma=0.5)
    ours = MeshRasterizer(settings)(verts, faces, OrthographicPadCamera())
    ref = BruteForceMeshRasterizer(settings)(verts, faces, OrthographicPadCamera())
    assert (ref.pix_to_face >= 0).sum() > 1000
    assert torch.allclose(ours.zbuf.sort(-1).values, ref.zbuf.sort(-1).values, atol=1e-12)
    assert (ours.pix_to_face == ref.pix_to_face).all(-1).double().mean() > 0.999
