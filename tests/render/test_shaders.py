"""Shaders: silhouettes, depth, per-vertex features and UV textures, with
gradchecks (float64, small meshes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from render_helpers import mesh_tensors, raycast_depth, seven_views

from egopressure.render import (
    DepthShader,
    FeatureShader,
    HardSilhouetteShader,
    MeshRasterizer,
    OrthographicPadCamera,
    PinholeCameras,
    RasterSettings,
    SoftSilhouetteShader,
    TextureShader,
)
from egopressure.render.debug import save_debug_render

SOFT = RasterSettings(faces_per_pixel=4, blur_sigma=1.0)


def _sphere():
    m = trimesh.creation.icosphere(2, radius=0.05)
    m.vertices = m.vertices * [1.0, 0.8, 0.6] + [0.004, 0.01, -0.05]
    return m


@pytest.fixture(scope="module")
def sphere_fragments():
    verts, faces = mesh_tensors(_sphere())
    cams = seven_views((48, 48))[[0, 3]]
    return verts, faces, cams, MeshRasterizer(SOFT)(verts, faces, cams)


def test_soft_silhouette_aggregates_coverage(sphere_fragments):
    _, faces, _, frags = sphere_fragments
    alpha = SoftSilhouetteShader()(frags, faces)
    d = torch.where(frags.pix_to_face >= 0, torch.sigmoid(-frags.dists / 1.0), 0.0)
    assert torch.allclose(alpha, 1 - torch.prod(1 - d, dim=-1), atol=1e-12)
    hard = HardSilhouetteShader()(frags, faces) > 0
    assert alpha.min() >= 0 and alpha.max() <= 1
    # SoftRas's edge swells the silhouette a little (faces on both sides of
    # the rim add up), it never shrinks it.
    soft_mask = alpha > 0.5
    assert not (hard & ~soft_mask).any()
    assert (soft_mask & hard).sum() / (soft_mask | hard).sum() > 0.8
    assert ((alpha > 0) & ~hard).sum() > 100, "a soft edge outside the hard silhouette"
    sharper = SoftSilhouetteShader(sigma=0.05)(frags, faces)
    assert (sharper - hard.double()).abs().sum() < (alpha - hard.double()).abs().sum()
    assert torch.equal(SoftSilhouetteShader(sigma=0.0)(frags, faces), hard.double())
    save_debug_render("soft_silhouette_softras", alpha[0], (0, 1))


def test_dibr_silhouette_is_opaque_inside(sphere_fragments):
    _, faces, _, frags = sphere_fragments
    alpha = SoftSilhouetteShader(edge="dibr")(frags, faces)
    hard = HardSilhouetteShader()(frags, faces) > 0
    assert (alpha[hard] == 1).all()
    outside = frags.valid & ~frags.inside
    d = torch.where(outside, torch.exp(-frags.dists.clamp(min=0) / 1.0), 0.0)
    assert torch.allclose(alpha[~hard], (1 - torch.prod(1 - d, dim=-1))[~hard], atol=1e-12)
    assert ((alpha > 0.05) & ~hard).sum() > 50
    save_debug_render("soft_silhouette_dibr", alpha[0], (0, 1))
    with pytest.raises(ValueError, match="edge"):
        SoftSilhouetteShader(edge="smooth")


def test_depth_shader_hard_and_soft(sphere_fragments):
    verts, faces, cams, frags = sphere_fragments
    hard = DepthShader()(frags, faces)
    covered = HardSilhouetteShader()(frags, faces) > 0
    hard_only = MeshRasterizer(RasterSettings())(verts, faces, cams)
    assert torch.allclose(hard[covered], hard_only.zbuf[..., 0][covered])
    assert (hard[~covered] == 0).all()
    assert (DepthShader(background=7.0)(frags, faces)[~covered] == 7.0).all()
    soft = DepthShader(mode="soft")(frags, faces)
    # Where the nearest slot covers the pixel, the opaque ("dibr") composite is the z-buffer.
    first_inside = frags.inside[..., 0]
    assert first_inside.sum() > 250
    assert torch.allclose(soft[first_inside], hard[first_inside], atol=1e-12)
    assert (soft[covered] - hard[covered]).abs().median() < 1e-9
    alpha = SoftSilhouetteShader(edge="dibr")(frags, faces)
    edge = (alpha > 0.01) & ~covered
    # Across the soft edge the composite fades towards the background (0).
    assert edge.sum() > 50
    z = hard[covered]
    mean_depth = soft[edge] / alpha[edge]  # the blurred faces' depths, weighted
    assert (mean_depth > z.min() - 0.01).all() and (mean_depth < z.max() + 0.01).all()
    assert torch.allclose(DepthShader(mode="soft", background=1.0)(frags, faces)[edge],
                          soft[edge] + (1 - alpha[edge]))
    with pytest.raises(ValueError, match="mode"):
        DepthShader(mode="fuzzy")


def test_feature_shader_interpolates_surface_points(hand_trimesh):
    verts, faces = mesh_tensors(hand_trimesh)
    cams = seven_views((40, 40))[[2]]
    frags = MeshRasterizer(RasterSettings())(verts, faces, cams)
    points = FeatureShader(verts)(frags, faces)  # (1, 1, H, W, 3) world surface points
    covered = frags.pix_to_face[..., 0] >= 0
    ref_depth, _ = raycast_depth(hand_trimesh, cams)
    cam_z = (points @ cams.R[0].T + cams.T[0])[..., 2]
    ok = covered[0].numpy() & np.isfinite(ref_depth)
    assert ok.sum() > 150
    np.testing.assert_allclose(cam_z[0].numpy()[ok], ref_depth[ok], atol=1e-5)
    assert (points[~covered] == 0).all()
    # Per-frame features: frame 1 gets the same features + 1.
    two = FeatureShader()(MeshRasterizer()(verts.expand(2, -1, -1), faces, cams), faces,
                          features=torch.cat([verts, verts + 1]))
    assert torch.allclose(two[1][covered[0]], two[0][covered[0]] + 1)
    soft = FeatureShader(mode="soft")(MeshRasterizer(SOFT)(verts, faces, cams), faces, features=torch.ones_like(verts))
    alpha = SoftSilhouetteShader(edge="dibr")(MeshRasterizer(SOFT)(verts, faces, cams), faces)
    assert torch.allclose(soft[..., 0], alpha, atol=1e-9), "soft blend of ones is the silhouette"
    with pytest.raises(ValueError, match="features"):
        FeatureShader()(frags, faces)


def _planar_uv(verts: torch.Tensor) -> torch.Tensor:
    """u, v in [0, 1] from the world x, y box of the mesh."""
    xy = verts[0, :, :2]
    return (xy - xy.min(0).values) / (xy.max(0).values - xy.min(0).values)


def test_texture_shader_samples_a_linear_texture_exactly():
    m = _sphere()
    verts, faces = mesh_tensors(m)
    uv = _planar_uv(verts) * 0.8 + 0.1  # stay inside the texel-centre range
    ht, wt = 32, 48
    # texel (i, j) stores (u, v) of its centre: bilinear reproduces (u, v).
    jj, ii = torch.meshgrid(torch.arange(wt), torch.arange(ht), indexing="xy")
    tex = torch.stack([(jj + 0.5) / wt, 1 - (ii + 0.5) / ht]).double()[None]  # (1, 2, Ht, Wt)
    cams = seven_views((40, 40))[[0, 5]]
    frags = MeshRasterizer()(verts, faces, cams)
    img = TextureShader(uv, faces, tex)(frags, faces)
    expect = FeatureShader(uv[None])(frags, faces)
    covered = frags.pix_to_face[..., 0] >= 0
    assert covered.sum() > 200
    assert torch.allclose(img[covered], expect[covered], atol=1e-9)
    save_debug_render("texture_uv_u", img[0, ..., 0], (0, 1))


def test_pressure_uv_texture_through_the_pad_camera():
    """The virtual pressure render: a 224 x 224 pressure UV map on a mesh seen
    from below lands on the Sensel grid (105 x 185)."""
    m = _sphere()
    m.vertices[:, 2] -= m.vertices[:, 2].max()  # touching the pad
    verts, faces = mesh_tensors(m)
    uv = _planar_uv(verts)
    pressure = torch.zeros(1, 1, 224, 224, dtype=torch.float64)
    pressure[..., 100:124, 100:124] = 1.0  # a blob in the middle of the UV map
    renderer_out = TextureShader(uv, faces)(MeshRasterizer(RasterSettings(cull_backfaces=True))(
        verts, faces, OrthographicPadCamera()), faces, texture=pressure)
    assert renderer_out.shape == (1, 1, 105, 185, 1)
    img = renderer_out[0, 0, ..., 0]
    assert img.max() == 1.0 and 0 < (img > 0.5).sum() < 200
    rows, cols = torch.nonzero(img > 0.5, as_tuple=True)
    # The blob sits under the middle of the mesh's x-y box.
    assert abs(cols.double().mean() - 92.5 - 0.004 / (0.24 / 185)) < 3
    save_debug_render("pad_pressure", img, (0, 1))


def test_texture_shader_bad_inputs():
    uv, uvf = torch.zeros(3, 2), torch.tensor([[0, 1, 2]])
    with pytest.raises(ValueError, match="uv must"):
        TextureShader(torch.zeros(3, 3), uvf)
    with pytest.raises(ValueError, match="uv_faces"):
        TextureShader(uv, torch.tensor([0, 1, 2]))
    frags = MeshRasterizer()(torch.tensor([[[0.0, 0, 1], [1, 0, 1], [0, 1, 1]]]), uvf,
                             PinholeCameras(torch.eye(3), torch.eye(3), torch.zeros(3), (4, 4)))
    with pytest.raises(ValueError, match="texture"):
        TextureShader(uv, uvf)(frags, uvf)
    with pytest.raises(ValueError, match="texture must"):
        TextureShader(uv, uvf, torch.zeros(4, 4, 3))(frags, uvf)


# -- gradcheck -----------------------------------------------------------------


def _small_scene(seed=0):
    """A tetrahedron in front of a 12 x 12 pinhole camera, float64."""
    rng = np.random.default_rng(seed)
    base = np.array([[-0.5, -0.45, 3.0], [0.55, -0.35, 3.2], [0.05, 0.6, 2.9], [0.02, -0.02, 2.4]])
    verts = torch.tensor(base + rng.normal(scale=0.03, size=base.shape), dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]])
    K = torch.tensor([[9.0, 0, 5.3], [0, 9.0, 5.6], [0, 0, 1]], dtype=torch.float64)
    cams = PinholeCameras(K, torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), (12, 12))
    return verts[None], faces, cams


def test_gradcheck_soft_silhouette():
    verts, faces, cams = _small_scene()
    rast = MeshRasterizer(RasterSettings(faces_per_pixel=4, blur_sigma=1.5))
    fn = lambda v: SoftSilhouetteShader()(rast(v, faces, cams), faces)  # noqa: E731
    assert fn(verts).std() > 0.1
    assert torch.autograd.gradcheck(fn, (verts.clone().requires_grad_(),), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_gradcheck_depth(mode):
    verts, faces, cams = _small_scene(1)
    rast = MeshRasterizer(RasterSettings(faces_per_pixel=3, blur_sigma=1.0))
    fn = lambda v: DepthShader(mode=mode)(rast(v, faces, cams), faces)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (verts.clone().requires_grad_(),), eps=1e-6, atol=1e-5)


def test_gradcheck_pad_camera_depth():
    verts, faces, _ = _small_scene(2)
    # Lay the tetrahedron over the pad: 5 cm wide, a few mm above it.
    pad_verts = (verts - verts.mean(1, keepdim=True)) * torch.tensor([0.05, 0.03, 0.01], dtype=torch.float64)
    pad_verts = pad_verts - torch.tensor([0.0, 0.0, 0.012], dtype=torch.float64)
    rast = MeshRasterizer(RasterSettings(faces_per_pixel=2, blur_sigma=0.5))

    def fn(v):
        return DepthShader(mode="soft")(rast(v, faces, OrthographicPadCamera()), faces)[..., 47:58, 87:98]

    assert (fn(pad_verts) > 0).sum() > 60
    assert torch.autograd.gradcheck(fn, (pad_verts.clone().requires_grad_(),), eps=1e-8, atol=1e-5, fast_mode=True)


def test_gradcheck_texture():
    verts, faces, cams = _small_scene(3)
    rng = torch.Generator().manual_seed(0)
    uv = torch.rand(4, 2, generator=rng, dtype=torch.float64) * 0.8 + 0.1
    texture = torch.rand(1, 2, 4, 5, generator=rng, dtype=torch.float64)
    rast = MeshRasterizer(RasterSettings(faces_per_pixel=2, blur_sigma=0.8))

    def fn(v, tex, uv_):
        return TextureShader(uv_, faces, tex, mode="soft")(rast(v, faces, cams), faces)

    args = (verts.clone().requires_grad_(), texture.clone().requires_grad_(), uv.clone().requires_grad_())
    assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-5)
    frags = rast(verts, faces, cams)
    hard = lambda tex, uv_: TextureShader(uv_, faces, tex)(frags, faces)  # noqa: E731
    assert torch.autograd.gradcheck(hard, args[1:], eps=1e-6, atol=1e-5, fast_mode=True)


def test_gradcheck_features():
    verts, faces, cams = _small_scene(4)
    feats = torch.randn(1, 4, 3, dtype=torch.float64)
    rast = MeshRasterizer(RasterSettings(faces_per_pixel=2, blur_sigma=0.8))
    fn = lambda v, f: FeatureShader(f)(rast(v, faces, cams), faces)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (verts.clone().requires_grad_(), feats.requires_grad_()), eps=1e-6,
                                    atol=1e-5)
