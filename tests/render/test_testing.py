"""The synthetic test scene: MANO-sized hand-like mesh and seven views."""

from __future__ import annotations

import numpy as np
import torch

from egopressure.render import MeshRasterizer, PinholeCameras, RasterSettings
from egopressure.render.testing import HAND_LIKE_FACES, hand_like_mesh, hand_like_trimesh, ring_of_views


def test_hand_like_mesh():
    m = hand_like_trimesh()
    assert len(m.faces) == HAND_LIKE_FACES == 1538 and m.is_winding_consistent
    assert (m.vertices[:, 2] < 0).all(), "above the pad"
    verts, faces = hand_like_mesh(dtype=torch.float64)
    assert verts.shape == (len(m.vertices), 3) and faces.shape == (1538, 3)


def test_ring_of_views_sees_the_hand_in_every_view():
    K, R, T = ring_of_views(image_size=(64, 64))
    assert K.shape == (7, 3, 3) and np.allclose(R @ R.transpose(0, 2, 1), np.eye(3))
    centres = -np.einsum("nji,nj->ni", R, T)
    assert (centres[:, 2] < 0).all(), "every camera sits above the pad"
    verts, faces = hand_like_mesh(dtype=torch.float64)
    cams = PinholeCameras(torch.tensor(K), torch.tensor(R), torch.tensor(T), (64, 64))
    cover = (MeshRasterizer(RasterSettings())(verts[None], faces, cams).pix_to_face[..., 0] >= 0).double()
    share = cover.mean(dim=(0, 2, 3))
    assert ((share > 0.05) & (share < 0.5)).all()
