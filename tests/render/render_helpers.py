"""Helpers of the renderer tests: the hand mesh, seven hand-centred views,
and an independent ray-casting reference (trimesh)."""

from __future__ import annotations

import numpy as np
import torch

from egopressure.render import PinholeCameras
from egopressure.render.testing import hand_like_trimesh, ring_of_views


def hand_mesh(center=(0.0, 0.0, -0.03)):
    """The MANO-format synthetic hand of `egopressure.hand` (778 vertices, 1538
    faces, template pose) when it is available, else the trimesh hand-like
    mesh; its box centred at `center` (world metres)."""
    import trimesh

    try:
        from egopressure.hand.synthetic import synthetic_hand
    except ImportError:
        synthetic_hand = None
    if synthetic_hand is None:
        return hand_like_trimesh(center)
    hand = synthetic_hand()
    verts = np.asarray(hand.v_template, dtype=np.float64)
    verts = verts - (verts.min(0) + verts.max(0)) / 2 + np.asarray(center)
    return trimesh.Trimesh(verts, np.asarray(hand.faces), process=False)


def seven_views(image_size=(96, 96), target=(0.0, 0.0, -0.03), dtype=torch.float64) -> PinholeCameras:
    K, R, T = ring_of_views(target=target, image_size=image_size)
    return PinholeCameras(torch.tensor(K, dtype=dtype), torch.tensor(R, dtype=dtype),
                          torch.tensor(T, dtype=dtype), image_size)


def raycast_depth(mesh, cameras: PinholeCameras) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast every pixel centre of every view against `mesh` (trimesh).

    Returns camera-z depth (N, H, W) metres (nan where missed) and the hit
    triangle (N, H, W) (-1 where missed)."""
    from trimesh.ray.ray_triangle import RayMeshIntersector

    origin, dirs = (t.detach().cpu().numpy() for t in cameras.pixel_rays())
    n, h, w = dirs.shape[:3]
    R, T = cameras.R.detach().cpu().numpy(), cameras.T.detach().cpu().numpy()
    depth = np.full((n, h, w), np.nan)
    tri = np.full((n, h, w), -1, dtype=np.int64)
    caster = RayMeshIntersector(mesh)
    for v in range(n):
        d = dirs[v].reshape(-1, 3)
        o = np.broadcast_to(origin[v], d.shape)
        index_tri, index_ray, loc = caster.intersects_id(o, d, multiple_hits=False, return_locations=True)
        z = (loc @ R[v].T + T[v])[:, 2]
        depth[v].reshape(-1)[index_ray] = z
        tri[v].reshape(-1)[index_ray] = index_tri
    return depth, tri


def mesh_tensors(mesh, dtype=torch.float64):
    return (torch.tensor(np.asarray(mesh.vertices), dtype=dtype)[None],
            torch.tensor(np.asarray(mesh.faces), dtype=torch.long))


def bumpy_sphere(seed=0, subdivisions=2):
    """A closed mesh without coplanar neighbours (so depth ties are rare)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions, radius=0.05)
    rng = np.random.default_rng(seed)
    m.vertices = m.vertices * (1 + 0.15 * rng.uniform(-1, 1, size=(len(m.vertices), 1))) + [0, 0.01, -0.05]
    return m


def two_frame_sphere_scene(views, image_size=(40, 40)):
    """The rasterizer oracle tests' scene: the bumpy sphere in two frames (the
    second moved 2 cm along every axis), seen by the `seven_views` subset
    `views`. Returns (verts (2, V, 3), faces (F, 3), cameras)."""
    verts, faces = mesh_tensors(bumpy_sphere())
    return torch.cat([verts, verts + 0.02]), faces, seven_views(image_size)[list(views)]
