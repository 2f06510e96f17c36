"""Obstacle depth of boxes (the pad and its pedestal) and depth culling."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from render_helpers import mesh_tensors, raycast_depth, seven_views

from egopressure.render import (
    HardSilhouetteShader,
    MeshRasterizer,
    OrthographicPadCamera,
    PinholeCameras,
    RasterSettings,
    box_mesh,
    cull_fragments,
    depth_culling_mask,
    render_obstacle_depth,
)
from egopressure.render.debug import save_debug_render

# The pad body (its top is the sensing surface, z = 0) and a pedestal under it.
PAD_BODY = [[-0.13, -0.08, 0.0], [0.13, 0.08, 0.012]]
PEDESTAL = [[-0.05, -0.04, 0.012], [0.05, 0.04, 0.10]]
BOXES = torch.tensor([PAD_BODY, PEDESTAL], dtype=torch.float64)


def test_box_mesh_is_closed_and_outward():
    verts, faces = box_mesh(BOXES)
    assert verts.shape == (16, 3) and faces.shape == (24, 3)
    for i in range(2):
        m = trimesh.Trimesh(verts.numpy(), faces.numpy()[12 * i:12 * (i + 1)], process=True)
        assert m.is_watertight and m.is_winding_consistent
        size = BOXES[i, 1] - BOXES[i, 0]
        assert m.volume == pytest.approx(float(size.prod()))  # positive: outward normals
    with pytest.raises(ValueError, match="boxes"):
        box_mesh(torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="max corner"):
        box_mesh(torch.tensor([[1.0, 0, 0], [0.0, 1, 1]]))


def test_obstacle_depth_matches_raycasting():
    cams = seven_views((48, 48))
    depth = render_obstacle_depth(BOXES, cams)
    assert depth.shape == (1, 7, 48, 48)
    verts, faces = box_mesh(BOXES)
    ref, _ = raycast_depth(trimesh.Trimesh(verts.numpy(), faces.numpy(), process=False), cams)
    ours = depth[0].numpy()
    hit = np.isfinite(ref)
    assert hit.mean() > 0.3
    assert np.array_equal(np.isinf(ours), ~hit)
    assert np.abs(ours[hit] - ref[hit]).max() < 1e-6
    save_debug_render("obstacle_depth", np.where(hit, ours, 0.0))


def test_per_frame_cameras_get_per_frame_obstacle_depth():
    cams = seven_views((24, 24))
    per_frame = PinholeCameras(cams.K.expand(3, 7, 3, 3), cams.R.expand(3, 7, 3, 3), cams.T.expand(3, 7, 3), (24, 24))
    depth = render_obstacle_depth(BOXES, per_frame)
    assert depth.shape == (3, 7, 24, 24)
    assert torch.equal(depth[2], render_obstacle_depth(BOXES, cams)[0])


def test_depth_culling_mask():
    rendered = torch.tensor([[[[0.0, 0.3], [0.5, 0.7]]]])
    obstacle = torch.tensor([[[[0.4, 0.4], [0.4, torch.inf]]]])
    assert torch.equal(depth_culling_mask(rendered, obstacle), torch.tensor([[[[1.0, 1.0], [0.0, 1.0]]]]))
    with pytest.raises(ValueError, match="obstacle_depth"):
        depth_culling_mask(rendered, obstacle[..., :1])


def test_culling_keeps_the_hand_in_front_of_the_pad(hand_trimesh):
    """A hand sunk half into the pad: culled against the pad's depth, its
    silhouette is what ray casting the hand and the boxes together shows of
    the hand."""
    hand = hand_trimesh.copy()
    hand.vertices = hand.vertices - [0.0, 0.0, hand.vertices[:, 2].mean()]
    cams = seven_views((48, 48), target=(0.0, 0.0, -0.01))
    verts, faces = mesh_tensors(hand)
    frags = MeshRasterizer(RasterSettings(faces_per_pixel=2))(verts, faces, cams)
    obstacle = render_obstacle_depth(BOXES, cams)
    culled = cull_fragments(frags, obstacle)
    mask = HardSilhouetteShader()(culled, faces)[0].numpy() > 0
    full = HardSilhouetteShader()(frags, faces)[0].numpy() > 0
    bv, bf = box_mesh(BOXES)
    scene = trimesh.util.concatenate([hand, trimesh.Trimesh(bv.numpy(), bf.numpy(), process=False)])
    _, tri = raycast_depth(scene, cams)
    expect = (tri >= 0) & (tri < len(hand.faces))
    assert (full & ~mask).sum() > 60, "the pad hides part of the hand"
    assert (mask & expect).sum() / (mask | expect).sum() > 0.99
    assert (culled.zbuf[culled.valid] < obstacle[..., None].expand_as(culled.zbuf)[culled.valid]).all()
    assert not culled.valid[~frags.valid].any()
    save_debug_render("depth_culling", np.concatenate([full, mask], axis=1).astype(np.float32))
    with pytest.raises(ValueError, match="obstacle_depth"):
        cull_fragments(frags, obstacle[:, :3])


def test_pad_camera_obstacle_depth_is_empty_or_behind():
    # Seen from under the pad, looking up, the boxes are all at depth <= 0 (below the pad plane).
    depth = render_obstacle_depth(BOXES, OrthographicPadCamera())
    assert depth.shape == (1, 1, 105, 185)
    assert (depth[torch.isfinite(depth)] <= 0).all()
