"""Renderer: one rasterization for several shaders, depth culling, and pose
recovery from seven silhouettes by gradient descent."""

from __future__ import annotations

import math

import pytest
import torch
from render_helpers import mesh_tensors, seven_views

from egopressure.render import (
    DepthShader,
    FeatureShader,
    MeshRasterizer,
    RasterSettings,
    Renderer,
    SoftSilhouetteShader,
    TextureShader,
    box_mesh,
    render_obstacle_depth,
)
from egopressure.render.debug import save_debug_render


class CountingRasterizer(MeshRasterizer):
    calls = 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return super().__call__(*args, **kwargs)


def test_one_rasterization_for_all_shaders(hand_trimesh):
    verts, faces = mesh_tensors(hand_trimesh)
    cams = seven_views((32, 32))
    uv = (verts[0, :, :2] - verts[0, :, :2].min(0).values) / 0.2
    rast = CountingRasterizer(RasterSettings(faces_per_pixel=3, blur_sigma=0.5))
    renderer = Renderer(rast, {"mask": SoftSilhouetteShader(), "depth": DepthShader(),
                               "rgb": TextureShader(uv, faces), "normal": FeatureShader()})
    out = renderer(verts, faces, cams, rgb={"texture": torch.rand(1, 3, 8, 8, dtype=torch.float64)},
                   normal={"features": torch.randn(1, verts.shape[1], 3, dtype=torch.float64)})
    assert rast.calls == 1
    assert out["mask"].shape == out["depth"].shape == (1, 7, 32, 32)
    assert out["rgb"].shape == out["normal"].shape == (1, 7, 32, 32, 3)
    frags = rast(verts, faces, cams)
    assert torch.equal(renderer.shade(frags, faces, rgb={"texture": torch.ones(1, 3, 2, 2, dtype=torch.float64)},
                                      normal={"features": verts})["depth"], out["depth"])
    with pytest.raises(ValueError, match="unknown shader"):
        renderer(verts, faces, cams, colour={})
    with pytest.raises(ValueError, match="at least one shader"):
        Renderer(rast, {})


def test_renderer_depth_culling(hand_trimesh):
    hand = hand_trimesh.copy()
    hand.vertices = hand.vertices - [0.0, 0.0, hand.vertices[:, 2].mean()]  # half inside the pad
    verts, faces = mesh_tensors(hand)
    cams = seven_views((48, 48), target=(0.0, 0.0, -0.01))
    boxes = torch.tensor([[[-0.13, -0.08, 0.0], [0.13, 0.08, 0.012]]], dtype=torch.float64)
    obstacle = render_obstacle_depth(boxes, cams)
    renderer = Renderer(MeshRasterizer(RasterSettings(faces_per_pixel=2, blur_sigma=0.5)),
                        {"mask": SoftSilhouetteShader(edge="dibr"), "depth": DepthShader()})
    full = renderer(verts, faces, cams)
    culled = renderer(verts, faces, cams, obstacle_depth=obstacle)
    hidden = (full["depth"] > 0) & (full["depth"] >= obstacle)
    assert hidden.sum() > 100
    assert (culled["depth"][hidden] == 0).all()
    # No covering fragment is left in front there: only the blur of visible parts nearby.
    assert (culled["mask"][hidden] < 1).all() and culled["mask"][hidden].mean() < 0.2
    assert (full["mask"][hidden] == 1).all()
    kept = (full["depth"] > 0) & (full["depth"] < obstacle)
    assert torch.equal(culled["depth"][kept], full["depth"][kept])


def _axis_angle_matrix(r: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle (3,) -> rotation (3, 3), differentiable (also at 0)."""
    theta2 = (r * r).sum()
    theta = torch.sqrt(theta2 + 1e-20)
    k = torch.zeros(3, 3, dtype=r.dtype)
    k = torch.stack([torch.stack([k[0, 0], -r[2], r[1]]), torch.stack([r[2], k[1, 1], -r[0]]),
                     torch.stack([-r[1], r[0], k[2, 2]])])
    return torch.eye(3, dtype=r.dtype) + torch.sin(theta) / theta * k + (1 - torch.cos(theta)) / (theta2 + 1e-20) * k @ k


def _l_shaped_mesh() -> tuple[torch.Tensor, torch.Tensor]:
    """Three boxes in an L with a knob: no symmetry, so the pose is unique."""
    boxes = torch.tensor([[[-0.05, -0.015, -0.04], [0.05, 0.015, -0.02]],
                          [[0.02, 0.015, -0.04], [0.05, 0.06, -0.02]],
                          [[-0.05, -0.015, -0.055], [-0.03, 0.005, -0.04]]])
    verts, faces = box_mesh(boxes)
    return verts[None].float(), faces


@pytest.mark.parametrize("edge", ["softras", "dibr"])
def test_recovers_pose_from_seven_silhouettes(edge):
    """Rotated by ~17 degrees and moved by 14 mm, the mesh is found again from
    its 7 hard silhouettes by Adam on (axis-angle, translation), with the soft
    silhouette sharpened from sigma 1 to 0.05 px^2 (coarse to fine)."""
    verts, faces = _l_shaped_mesh()
    centre = verts[0].mean(0)
    cams = seven_views((96, 96), dtype=torch.float32)

    def posed(rot, trans):
        return ((verts[0] - centre) @ _axis_angle_matrix(rot).T + centre + trans)[None]

    true_rot = torch.tensor([0.12, -0.18, 0.25])
    true_trans = torch.tensor([0.012, -0.008, 0.010])  # metres
    target = Renderer(MeshRasterizer(), {"mask": SoftSilhouetteShader(sigma=0.0)})(
        posed(true_rot, true_trans), faces, cams)["mask"]
    rot = torch.zeros(3, requires_grad=True)
    trans = torch.zeros(3, requires_grad=True)
    renderers = [Renderer(MeshRasterizer(RasterSettings(faces_per_pixel=4, blur_sigma=sigma)),
                          {"mask": SoftSilhouetteShader(edge=edge)}) for sigma in (1.0, 0.25, 0.05)]
    opt = torch.optim.Adam([{"params": [rot], "lr": 0.02}, {"params": [trans], "lr": 0.002}])
    steps = 100
    for step in range(steps):
        mask = renderers[step * 3 // (steps + 1)](posed(rot, trans), faces, cams)["mask"]
        loss = ((mask - target) ** 2).mean()
        if step == 0:
            start_loss = loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    save_debug_render(f"recovery_{edge}", torch.cat([mask[0].detach(), target[0]], dim=1), (0, 1))
    rel = _axis_angle_matrix(rot.detach()).T @ _axis_angle_matrix(true_rot)
    angle_deg = math.degrees(math.acos(max(-1.0, min(1.0, (rel.trace().item() - 1) / 2))))
    err_mm = (trans.detach() - true_trans).norm().item() * 1000
    assert angle_deg < 1.5, f"rotation error {angle_deg:.2f} deg"
    assert err_mm < 1.0, f"translation error {err_mm:.2f} mm"
    assert loss.item() < 0.1 * start_loss
