"""MeshRasterizer: against trimesh ray casting, against the brute-force
rasterizer, and on the edge cases (near plane, degenerate faces, empty input)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from render_helpers import bumpy_sphere, mesh_tensors, raycast_depth, seven_views

from egopressure.render import (
    BruteForceMeshRasterizer,
    MeshRasterizer,
    OrthographicPadCamera,
    PinholeCameras,
    RasterSettings,
)
from egopressure.render.debug import save_debug_render
from egopressure.rig.pad import grid_to_pad_xy

HARD = RasterSettings()


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _interior(mask: np.ndarray) -> np.ndarray:
    """Pixels whose 4-neighbours are all in `mask` (N, H, W)."""
    m = mask.copy()
    m[:, 1:-1, 1:-1] &= mask[:, :-2, 1:-1] & mask[:, 2:, 1:-1] & mask[:, 1:-1, :-2] & mask[:, 1:-1, 2:]
    m[:, [0, -1], :] = False
    m[:, :, [0, -1]] = False
    return m


@pytest.fixture(scope="module")
def hand_reference(hand_trimesh):
    cams = seven_views((96, 96))
    return cams, raycast_depth(hand_trimesh, cams)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_hand_depth_and_silhouette_match_raycasting(hand_trimesh, hand_reference, dtype):
    cams, (ref_depth, _) = hand_reference
    verts, faces = mesh_tensors(hand_trimesh, dtype)
    frags = MeshRasterizer(HARD)(verts, faces, cams.to(dtype=dtype))
    depth = torch.where(frags.pix_to_face[..., 0] >= 0, frags.zbuf[..., 0], torch.nan)[0].double().numpy()
    ours, ref = np.isfinite(depth), np.isfinite(ref_depth)
    save_debug_render(f"hand_depth_{dtype}", np.nan_to_num(depth, nan=0.0))
    for v in range(7):
        assert _iou(ours[v], ref[v]) >= 0.999, f"view {v}: silhouette IoU {_iou(ours[v], ref[v])}"
    interior = _interior(ours & ref)
    assert interior.sum() > 3000
    err = np.abs(depth - ref_depth)[interior]
    assert err.max() < 1e-5, f"max depth error {err.max()} m"


def _random_soup(seed: int, n: int = 40) -> trimesh.Trimesh:
    rng = np.random.default_rng(seed)
    centres = rng.uniform([-0.06, -0.06, -0.08], [0.06, 0.06, 0.0], size=(n, 1, 3))
    tris = centres + rng.normal(scale=0.025, size=(n, 3, 3))
    return trimesh.Trimesh(tris.reshape(-1, 3), np.arange(3 * n).reshape(n, 3), process=False)


@pytest.mark.parametrize("seed", [0, 1])
def test_random_meshes_match_raycasting(seed):
    mesh = _random_soup(seed)
    cams = seven_views((64, 64))[[0, 3, 5]]
    ref_depth, _ = raycast_depth(mesh, cams)
    verts, faces = mesh_tensors(mesh)
    frags = MeshRasterizer(RasterSettings(tile_size=4))(verts, faces, cams)
    depth = torch.where(frags.pix_to_face[..., 0] >= 0, frags.zbuf[..., 0], torch.nan)[0].numpy()
    ours, ref = np.isfinite(depth), np.isfinite(ref_depth)
    assert _iou(ours, ref) >= 0.999
    both = ours & ref
    assert np.abs(depth - ref_depth)[both].max() < 1e-5


def test_perspective_correct_barycentrics():
    """Barycentric blends of the world vertices lie on the pixel's ray at zbuf."""
    mesh = _random_soup(3, 20)
    cams = seven_views((48, 48))[[1, 4]]
    verts, faces = mesh_tensors(mesh)
    frags = MeshRasterizer(RasterSettings(faces_per_pixel=3))(verts, faces, cams)
    valid = frags.pix_to_face >= 0
    p2f = frags.pix_to_face.clamp(min=0)
    world = (verts[0][faces[p2f]] * frags.bary_coords[..., None]).sum(-2)  # (1, N, H, W, K, 3)
    n_idx = torch.arange(2)[None, :, None, None, None].expand_as(p2f)
    xy, z = cams.project(world[valid].reshape(1, -1, 3))
    xy, z = xy[0][n_idx[valid], torch.arange(valid.sum())], z[0][n_idx[valid], torch.arange(valid.sum())]
    rows, cols = torch.nonzero(valid, as_tuple=True)[2:4]
    assert torch.allclose(xy, torch.stack([cols + 0.5, rows + 0.5], -1).double(), atol=1e-6)
    assert torch.allclose(z, frags.zbuf[valid], atol=1e-9)
    assert torch.allclose(frags.bary_coords[valid].sum(-1), torch.ones(()).double())
    assert (frags.bary_coords[valid] >= -1e-9).all()


def test_hard_slots_are_sorted_by_depth():
    verts, faces = mesh_tensors(bumpy_sphere(1))
    frags = MeshRasterizer(RasterSettings(faces_per_pixel=4))(verts, faces, seven_views((48, 48)))
    z, valid = frags.zbuf, frags.pix_to_face >= 0
    assert (valid[..., 1].sum() > 0) and frags.inside[valid].all()
    both = valid[..., 1:] & valid[..., :-1]
    assert ((z[..., 1:] - z[..., :-1])[both] >= -1e-12).all()
    assert not (valid[..., 1:] & ~valid[..., :-1]).any(), "filled slots come first"


def test_soft_mode_keeps_faces_near_the_edge():
    verts, faces = mesh_tensors(bumpy_sphere())
    cams = seven_views((48, 48))[[0]]
    settings = RasterSettings(faces_per_pixel=4, blur_sigma=1.0)
    frags = MeshRasterizer(settings)(verts, faces, cams)
    hard = MeshRasterizer(HARD)(verts, faces, cams)
    outside = (frags.pix_to_face[..., 0] >= 0) & (hard.pix_to_face[..., 0] < 0)
    assert outside.sum() > 50, "a ring of blurred pixels around the silhouette"
    d = frags.dists[outside.unsqueeze(-1).expand_as(frags.dists) & (frags.pix_to_face >= 0)]
    assert (d > 0).all() and (d < 2.5 * settings.blur_radius**2).all()


def test_signed_distance_of_one_triangle():
    # A triangle in the plane z = 1 of a camera with f = 1 px/unit: raster = (x, y) + .5.
    tri = torch.tensor([[[2.13, 3.07, 1.0], [17.21, 5.11, 1.0], [6.05, 14.17, 1.0]]], dtype=torch.float64)
    cams = PinholeCameras(torch.eye(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64),
                          torch.zeros(3, dtype=torch.float64), (20, 20))
    frags = MeshRasterizer(RasterSettings(blur_sigma=2.0))(tri, torch.tensor([[0, 1, 2]]), cams)
    a, b, c = (tri[0, :, :2] + 0.5).numpy()
    ys, xs = np.mgrid[0:20, 0:20] + 0.5
    p = np.stack([xs, ys], -1)

    def seg(p, u, v):
        t = np.clip(((p - u) @ (v - u)) / ((v - u) @ (v - u)), 0, 1)
        return (((p - u) - t[..., None] * (v - u)) ** 2).sum(-1)

    d2 = np.minimum(np.minimum(seg(p, a, b), seg(p, b, c)), seg(p, c, a))
    cross = lambda u, v: (v - u)[0] * (p - u)[..., 1] - (v - u)[1] * (p - u)[..., 0]  # noqa: E731
    inside = (cross(a, b) > 0) & (cross(b, c) > 0) & (cross(c, a) > 0)
    expect = np.where(inside, -d2, d2)
    radius2 = RasterSettings(blur_sigma=2.0).blur_radius ** 2
    kept = frags.pix_to_face[0, 0, :, :, 0].numpy() >= 0
    np.testing.assert_allclose(frags.dists[0, 0, :, :, 0].numpy()[kept], expect[kept], atol=1e-9)
    assert np.array_equal(frags.inside[0, 0, :, :, 0].numpy(), inside)
    assert kept[expect < radius2].all(), "every pixel within the blur radius is kept"
    assert (expect[kept] < 2 * radius2).all()


def test_backface_culling_pinhole_and_pad_camera():
    mesh = trimesh.creation.icosphere(2, radius=0.05)  # convex: one front face per pixel
    mesh.vertices = mesh.vertices + [0.00031, 0.01017, -0.05]  # keep edges off the cell centres
    verts, faces = mesh_tensors(mesh)
    cams = seven_views((40, 40))
    both = MeshRasterizer(RasterSettings(faces_per_pixel=2))(verts, faces, cams)
    front = MeshRasterizer(RasterSettings(faces_per_pixel=2, cull_backfaces=True))(verts, faces, cams)
    assert (both.pix_to_face[..., 1] >= 0).sum() > 1000  # the back side is behind the front side
    assert not (front.pix_to_face[..., 1] >= 0).any()
    assert torch.equal(front.pix_to_face[..., 0], both.pix_to_face[..., 0])
    flipped = MeshRasterizer(RasterSettings(cull_backfaces=True))(verts, faces.flip(-1), cams)
    assert torch.equal(flipped.pix_to_face[..., 0], both.pix_to_face[..., 1]), "inward faces: only the far side"
    pad = OrthographicPadCamera()
    both = MeshRasterizer(RasterSettings(faces_per_pixel=2))(verts, faces, pad)
    front = MeshRasterizer(RasterSettings(faces_per_pixel=2, cull_backfaces=True))(verts, faces, pad)
    assert (both.pix_to_face[..., 1] >= 0).sum() > 200 and not (front.pix_to_face[..., 1] >= 0).any()
    assert torch.equal(front.pix_to_face[..., 0], both.pix_to_face[..., 0])
    # Seen from below, the nearest surface is the bottom (largest z) of the sphere.
    z = torch.where(front.pix_to_face[..., 0] >= 0, front.zbuf[..., 0], torch.inf)
    assert abs(z.min().item() - (-verts[0, :, 2].max().item())) < 2e-3


def test_pad_camera_box_resting_on_the_pad_has_zero_depth_at_contact():
    from egopressure.render import box_mesh

    box = torch.tensor([[[-0.031, -0.017, -0.02], [0.043, 0.022, 0.0]]], dtype=torch.float64)
    verts, faces = box_mesh(box)
    frags = MeshRasterizer(HARD)(verts[None], faces, OrthographicPadCamera())
    covered = frags.pix_to_face[0, 0, :, :, 0] >= 0
    rows, cols = np.mgrid[0:105, 0:185]
    x, y = grid_to_pad_xy(cols + 0.5, rows + 0.5)
    expect = (x > -0.031) & (x < 0.043) & (y > -0.017) & (y < 0.022)
    assert np.array_equal(covered.numpy(), expect)
    assert (frags.zbuf[0, 0, :, :, 0][covered] == 0).all(), "depth is exactly 0 at contact"
    # Lifted by 5 mm it is 5 mm away.
    lifted = MeshRasterizer(HARD)((verts - torch.tensor([0, 0, 0.005], dtype=torch.float64))[None], faces,
                                  OrthographicPadCamera())
    assert torch.allclose(lifted.zbuf[0, 0, :, :, 0][covered], torch.tensor(0.005, dtype=torch.float64))


def test_pad_camera_matches_raycasting_from_below(hand_trimesh):
    mesh = hand_trimesh.copy()
    mesh.vertices = mesh.vertices - [0, 0, mesh.vertices[:, 2].max() + 0.001]  # lowest point 1 mm above
    verts, faces = mesh_tensors(mesh)
    frags = MeshRasterizer(HARD)(verts, faces, OrthographicPadCamera())
    depth = torch.where(frags.pix_to_face[..., 0] >= 0, frags.zbuf[..., 0], torch.nan)[0, 0].numpy()
    rows, cols = np.mgrid[0:105, 0:185]
    x, y = grid_to_pad_xy(cols + 0.5, rows + 0.5)
    origins = np.stack([x, y, np.full_like(x, 1.0)], -1).reshape(-1, 3)
    dirs = np.broadcast_to([0.0, 0.0, -1.0], origins.shape)
    from trimesh.ray.ray_triangle import RayMeshIntersector

    _, index_ray, loc = RayMeshIntersector(mesh).intersects_id(origins, dirs, multiple_hits=False,
                                                                return_locations=True)
    ref = np.full(105 * 185, np.nan)
    ref[index_ray] = -loc[:, 2]
    ref = ref.reshape(105, 185)
    save_debug_render("pad_camera_hand_depth", np.nan_to_num(depth, nan=0.0))
    assert _iou(np.isfinite(depth), np.isfinite(ref)) >= 0.999
    both = _interior((np.isfinite(depth) & np.isfinite(ref))[None])[0]
    assert np.abs(depth - ref)[both].max() < 1e-5
    assert abs(np.nanmin(depth) - 0.001) < 1e-3


# -- edge cases ----------------------------------------------------------------


def _camera_at_origin(size=(32, 32)) -> PinholeCameras:
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 15.5], [0, 0, 1]], dtype=torch.float64)
    return PinholeCameras(K, torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), size)


def _check_defined(frags, verts):
    for name in ("zbuf", "dists", "bary_coords"):
        assert torch.isfinite(getattr(frags, name)).all(), name
    loss = frags.zbuf.sum() + frags.dists.sum() + frags.bary_coords.sum()
    if verts.requires_grad:
        (grad,) = torch.autograd.grad(loss, verts, allow_unused=True)
        assert grad is None or torch.isfinite(grad).all()


@pytest.mark.parametrize("settings", [HARD, RasterSettings(faces_per_pixel=3, blur_sigma=1.0)])
def test_faces_behind_and_crossing_the_near_plane_are_culled(settings):
    verts = torch.tensor([[
        [-0.2, -0.2, 1.0], [0.2, -0.2, 1.0], [0.0, 0.2, 1.0],  # in front
        [-0.2, -0.2, -1.0], [0.2, -0.2, -1.0], [0.0, 0.2, -1.0],  # behind the camera
        [-0.1, -0.1, 0.5], [0.3, 0.0, -0.5], [0.0, 0.3, 0.5],  # crossing the near plane
        [-0.1, -0.1, 0.005], [0.1, -0.1, 0.005], [0.0, 0.1, 0.005],  # nearer than znear = 0.01
    ]], dtype=torch.float64, requires_grad=True)
    faces = torch.arange(12).reshape(4, 3)
    frags = MeshRasterizer(settings)(verts, faces, _camera_at_origin())
    drawn = set(frags.pix_to_face[frags.pix_to_face >= 0].tolist())
    assert drawn == {0}
    _check_defined(frags, verts)


def test_degenerate_faces_are_not_drawn_and_keep_gradients_finite():
    verts = torch.tensor([[
        [-0.2, -0.2, 1.0], [0.2, -0.2, 1.0], [0.0, 0.2, 1.0],
        [0.0, 0.0, 0.9], [0.1, 0.1, 0.9], [0.2, 0.2, 0.9],  # collinear
        [0.05, 0.0, 0.8], [0.05, 0.0, 0.8], [0.05, 0.0, 0.8],  # a point
        [0.0, 0.0, 0.5], [0.0, 0.0, 0.7], [0.0, 0.1, 0.9],  # edge-on: along the view ray
    ]], dtype=torch.float64, requires_grad=True)
    faces = torch.arange(12).reshape(4, 3)
    for settings in (HARD, RasterSettings(faces_per_pixel=4, blur_sigma=1.0)):
        frags = MeshRasterizer(settings)(verts, faces, _camera_at_origin())
        assert set(frags.pix_to_face[frags.pix_to_face >= 0].tolist()) == {0}
        _check_defined(frags, verts)


def test_mesh_outside_the_view_renders_nothing():
    verts, faces = mesh_tensors(bumpy_sphere())
    frags = MeshRasterizer(RasterSettings(faces_per_pixel=2, blur_sigma=1.0))(
        (verts + torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)).requires_grad_(), faces, seven_views((32, 32)))
    assert (frags.pix_to_face == -1).all() and (frags.zbuf == -1).all()


def test_empty_inputs():
    cams = seven_views((16, 24))
    verts, faces = mesh_tensors(bumpy_sphere())
    r = MeshRasterizer(RasterSettings(faces_per_pixel=2))
    empty_batch = r(verts[:0], faces, cams)
    assert empty_batch.pix_to_face.shape == (0, 7, 16, 24, 2) and empty_batch.bary_coords.shape == (0, 7, 16, 24, 2, 3)
    no_faces = r(verts, faces[:0], cams)
    assert no_faces.pix_to_face.shape == (1, 7, 16, 24, 2) and (no_faces.pix_to_face == -1).all()
    no_verts = r(verts[:, :0], faces[:0], cams)
    assert (no_verts.pix_to_face == -1).all()
    for rast in (r, BruteForceMeshRasterizer(r.settings)):
        assert rast(verts[:0], faces[:0], OrthographicPadCamera()).zbuf.shape == (0, 1, 105, 185, 2)


def test_triangle_larger_than_the_image():
    verts = torch.tensor([[[-50.0, -50.0, 2.0], [50.0, -50.0, 2.0], [0.0, 50.0, 2.0]]], dtype=torch.float64)
    frags = MeshRasterizer(HARD)(verts, torch.tensor([[0, 1, 2]]), _camera_at_origin())
    assert (frags.pix_to_face == 0).all()
    assert torch.allclose(frags.zbuf, torch.tensor(2.0, dtype=torch.float64))


def test_non_finite_vertices_are_culled():
    verts = torch.tensor([[[-0.2, -0.2, 1.0], [0.2, -0.2, 1.0], [0.0, 0.2, 1.0], [0.1, 0.1, float("nan")]]],
                         dtype=torch.float64)
    frags = MeshRasterizer(HARD)(verts, torch.tensor([[0, 1, 2], [0, 1, 3]]), _camera_at_origin())
    assert set(frags.pix_to_face[frags.pix_to_face >= 0].tolist()) == {0}


def test_bad_inputs_name_the_field():
    cams = _camera_at_origin()
    verts = torch.zeros(1, 3, 3)
    with pytest.raises(ValueError, match="verts"):
        MeshRasterizer()(torch.zeros(3, 3), torch.tensor([[0, 1, 2]]), cams)
    with pytest.raises(ValueError, match="faces index"):
        MeshRasterizer()(verts, torch.tensor([[0, 1, 3]]), cams)
    with pytest.raises(ValueError, match="faces must be"):
        MeshRasterizer()(verts, torch.tensor([0, 1, 2]), cams)
    with pytest.raises(ValueError, match="cameras"):
        MeshRasterizer()(verts, torch.tensor([[0, 1, 2]]), object())
    with pytest.raises(ValueError, match="faces_per_pixel"):
        RasterSettings(faces_per_pixel=0)


def test_per_frame_cameras_render_each_frame_with_its_own_crop(hand_trimesh):
    verts, faces = mesh_tensors(hand_trimesh)
    shared = seven_views((48, 48))
    K = shared.K.expand(2, 7, 3, 3).clone()
    K[1, :, 0, 2] -= 8.0  # frame 1: crop shifted 8 px to the right
    per_frame = PinholeCameras(K, shared.R.expand(2, 7, 3, 3), shared.T.expand(2, 7, 3), (48, 48))
    frags = MeshRasterizer(HARD)(verts.expand(2, -1, -1), faces, per_frame)
    ref = MeshRasterizer(HARD)(verts, faces, shared)
    assert torch.equal(frags.pix_to_face[0], ref.pix_to_face[0])
    assert torch.equal(frags.pix_to_face[1, :, :, :-8], ref.pix_to_face[0, :, :, 8:])


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(hand_trimesh):
    verts, faces = mesh_tensors(hand_trimesh, torch.float32)
    cams = seven_views((64, 64), dtype=torch.float32)
    settings = RasterSettings(faces_per_pixel=4, blur_sigma=0.5)
    cpu = MeshRasterizer(settings)(verts, faces, cams)
    gpu = MeshRasterizer(settings)(verts.cuda(), faces.cuda(), cams.to("cuda"))
    assert gpu.zbuf.is_cuda
    same = (gpu.pix_to_face.cpu() == cpu.pix_to_face).float().mean()
    assert same > 0.999
    hard_cpu = MeshRasterizer(HARD)(verts, faces, cams)
    hard_gpu = MeshRasterizer(HARD)(verts.cuda(), faces.cuda(), cams.to("cuda"))
    assert torch.allclose(hard_gpu.zbuf.cpu(), hard_cpu.zbuf, atol=1e-5)


def _reference_pairs(face_xy, face_z, valid, fq, x, y, inside, perspective):
    """The pair evaluation written plainly (autograd through every step):
    depth (Q,), barycentrics (Q, 3), signed squared distance (Q,)."""
    fx, fy = face_xy[..., 0].reshape(-1, 3)[fq], face_xy[..., 1].reshape(-1, 3)[fq]  # (Q, 3)
    z = face_z.reshape(-1, 3)[fq]
    ok = valid.reshape(-1)[fq][:, None]
    ex, ey = fx.roll(-1, -1) - fx, fy.roll(-1, -1) - fy
    area2 = torch.where(ok, ex[:, :1] * -ey[:, 2:] - ey[:, :1] * -ex[:, 2:], 1.0)
    x, y = x[:, None], y[:, None]
    dx, dy = x - fx, y - fy
    w = ((ex * dy - ey * dx) / area2).roll(2, -1)  # barycentric of vertex i + 2 from edge i
    t = ((dx * ex + dy * ey) / (ex**2 + ey**2)).clamp(0.0, 1.0)
    d2 = ((dx - t * ex) ** 2 + (dy - t * ey) ** 2).amin(-1)
    clipped = w.clamp_min(0.0)
    w = torch.where(inside[:, None], w, clipped / clipped.sum(-1, keepdim=True).clamp_min(1e-12))
    if perspective:
        u = w / z
        return 1 / u.sum(-1), u / u.sum(-1, keepdim=True), torch.where(inside, -d2, d2)
    return (w * z).sum(-1), w, torch.where(inside, -d2, d2)


@pytest.mark.parametrize("settings", [RasterSettings(faces_per_pixel=4, blur_sigma=0.5),
                                      RasterSettings(faces_per_pixel=2, blur_sigma=2.0, max_pairs_per_chunk=5000),
                                      HARD])
@pytest.mark.parametrize("outputs", ["all", "dists", "zbuf", "bary"])
def test_fragments_and_gradients_match_plain_autograd(hand_trimesh, settings, outputs, monkeypatch):
    """The pair evaluation is chunked and its backward written by hand (only
    the nearest edge of each pair is kept; outputs without a gradient are
    skipped): fragments and vertex gradients equal plain autograd through
    the textbook formulas, for every subset of differentiated outputs."""
    from egopressure.render import rasterize
    from egopressure.render.face_selection import select_tiled
    from egopressure.render.face_setup import setup_faces

    monkeypatch.setattr(rasterize, "_EVAL_CHUNK", 499)  # several chunks, one of them partial
    verts, faces = mesh_tensors(hand_trimesh)
    cams = seven_views((40, 40))
    verts = verts.clone().requires_grad_()
    setup = setup_faces(verts, faces, cams, settings)
    with torch.no_grad():
        sel = select_tiled(setup, settings)
    frags = rasterize.evaluate_fragments(setup, sel, settings.blur_sigma)
    k = settings.faces_per_pixel
    flat = sel.face.reshape(-1)
    q = (flat >= 0).nonzero().squeeze(1)
    pixel = q // k
    fq = (pixel // (40 * 40)) * faces.shape[0] + flat[q]
    x, y = (pixel % 40).double() + 0.5, ((pixel // 40) % 40).double() + 0.5
    inside = sel.inside.reshape(-1)[q]
    z, bary, dists = _reference_pairs(setup.face_xy, setup.face_z, setup.valid, fq, x, y, inside, True)
    assert q.numel() > 2 * 499
    assert torch.allclose(frags.zbuf.reshape(-1)[q], z, atol=1e-12)
    assert torch.allclose(frags.bary_coords.reshape(-1, 3)[q], bary, atol=1e-12)
    assert torch.allclose(frags.dists.reshape(-1)[q], dists, atol=1e-10)
    empty = flat < 0
    assert (frags.zbuf.reshape(-1)[empty] == -1).all() and (frags.dists.reshape(-1)[empty] == -1).all()
    assert (frags.bary_coords.reshape(-1, 3)[empty] == -1).all()

    g = torch.Generator().manual_seed(1)
    wz, wd = torch.randn(q.shape, generator=g, dtype=z.dtype), torch.randn(q.shape, generator=g, dtype=z.dtype)
    wb = torch.randn(bary.shape, generator=g, dtype=z.dtype)
    use = {"all": (1, 1, 1), "dists": (0, 0, 1), "zbuf": (1, 0, 0), "bary": (0, 1, 0)}[outputs]
    terms = [(frags.zbuf.reshape(-1)[q] * wz).sum(), (frags.bary_coords.reshape(-1, 3)[q] * wb).sum(),
             (frags.dists.reshape(-1)[q] * wd).sum()]
    ref_terms = [(z * wz).sum(), (bary * wb).sum(), (dists * wd).sum()]
    got = torch.autograd.grad(sum(t for t, u in zip(terms, use) if u), verts, retain_graph=True)[0]
    expect = torch.autograd.grad(sum(t for t, u in zip(ref_terms, use) if u), verts)[0]
    assert got.abs().max() > 0
    assert torch.allclose(got, expect, atol=1e-9 * expect.abs().max())


@pytest.mark.parametrize("perspective", [True, False])
def test_hand_written_pair_backward_matches_autograd(perspective):
    """The rasterizer's backward is written by hand: it must equal autograd
    through the forward formulas (`_evaluate_chunk`), w.r.t. the vertices
    (inside and outside pixels, clipped barycentrics, segment ends), also
    for the pad camera's linear depth."""
    from egopressure.render.rasterize import _evaluate_chunk, _PairEvaluation

    g = torch.Generator().manual_seed(0)
    n_faces, q = 400, 3000
    verts = (torch.rand(n_faces, 3, 2, generator=g, dtype=torch.float64) * 10).requires_grad_()
    depth = (torch.rand(n_faces, 3, generator=g, dtype=torch.float64) + 0.5).requires_grad_()
    fx, fy = verts[..., 0], verts[..., 1]
    ex0, ey0 = fx.roll(-1, -1) - fx, fy.roll(-1, -1) - fy
    area2 = ex0[:, :1] * -ey0[:, 2:] - ey0[:, :1] * -ex0[:, 2:]
    ex, ey = ex0.roll(-1, -1), ey0.roll(-1, -1)
    rec = torch.cat([fx.roll(-1, -1), fy.roll(-1, -1), ex, ey, 1 / area2, 1 / depth if perspective else depth],
                    -1).t().contiguous()
    inv_len2 = (1 / (ex**2 + ey**2)).detach().t().contiguous()
    fq = torch.randint(0, n_faces, (q,), generator=g)
    x, y = (torch.rand(2, q, generator=g, dtype=torch.float64) * 12 - 1).unbind(0)
    with torch.no_grad():
        r = rec[:, fq]
        inside = (((r[6:9] * (y - r[3:6]) - r[9:12] * (x - r[0:3])) * r[12]) >= 0).all(0)
    slots = torch.randperm(2 * q, generator=g)[:q]
    grads = (torch.randn(q, generator=g, dtype=torch.float64), torch.randn(q, 3, generator=g, dtype=torch.float64),
             torch.randn(q, generator=g, dtype=torch.float64))
    z, bary, dists, _ = _evaluate_chunk(rec[:, fq], inv_len2[:, fq], x, y, inside, perspective)
    expect = torch.autograd.grad((z, bary.t(), dists), (verts, depth), grads, retain_graph=True)
    dense = _PairEvaluation.apply(rec, inv_len2, slots, fq, x, y, inside, (2 * q, perspective, 700))
    got = torch.autograd.grad([d[slots] for d in dense], (verts, depth), grads)
    assert 0.02 < inside.double().mean() < 0.5
    for a, b in zip(got, expect):
        assert torch.allclose(a, b, atol=1e-9)
