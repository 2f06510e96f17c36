"""Synthetic scenes for the renderer's tests and benchmarks: a hand-like mesh
of MANO's size and face count, and a ring of seven hand-centred views.

The hand-like mesh is no MANO model: a palm ellipsoid and five capsule
fingers (overlapping, not merged), open at the wrist like MANO, 1538 faces.
"""

from __future__ import annotations

import numpy as np
import torch

from egopressure.rig.camera import look_at

HAND_LIKE_FACES = 1538
"""Face count of `hand_like_trimesh` (MANO's)."""


def _align_z(direction) -> np.ndarray:
    """Rotation (3, 3) taking +z onto the unit vector along `direction`."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    v, c = np.cross([0.0, 0.0, 1.0], d), d[2]
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _capsule_between(start, direction, length: float, radius: float, count):
    import trimesh

    cap = trimesh.creation.capsule(height=length, radius=radius, count=list(count))  # along z, centred
    d = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    cap.vertices = cap.vertices @ _align_z(d).T + np.asarray(start) + d * length / 2
    return cap


def hand_like_trimesh(center=(0.0, 0.0, -0.03)):
    """A right-hand-like mesh (trimesh.Trimesh), palm down over the pad,
    fingers along +y and bent a little towards it, thumb out towards -x;
    1538 faces, metres, world frame (z < 0 is above the pad). `center` is the
    palm centre."""
    import trimesh

    palm = trimesh.creation.uv_sphere(1.0, count=[14, 12])
    palm.apply_scale([0.042, 0.048, 0.014])
    # Open the palm at the wrist (-y) like MANO: drop the 6 faces nearest it.
    wrist = np.array([0.0, -0.048, 0.0])
    drop = np.argsort(np.linalg.norm(palm.triangles_center - wrist, axis=1))[:6]
    palm.update_faces(np.setdiff1d(np.arange(len(palm.faces)), drop))
    palm.remove_unreferenced_vertices()
    parts = [palm]
    # (x of the knuckle, length, radius, downward slope, sideways spread)
    fingers = [(-0.026, 0.066, 0.0085, 0.20, -0.10), (-0.009, 0.074, 0.0090, 0.15, -0.03),
               (0.009, 0.071, 0.0088, 0.18, 0.03), (0.026, 0.058, 0.0080, 0.25, 0.12)]
    for x, length, radius, slope, spread in fingers:
        parts.append(_capsule_between([x, 0.036, 0.0], [spread, 1.0, slope], length, radius, (12, 8)))
    parts.append(_capsule_between([-0.030, -0.012, 0.002], [-1.0, 0.6, 0.25], 0.05, 0.0105, (10, 10)))
    mesh = trimesh.util.concatenate(parts)
    mesh.vertices = mesh.vertices + np.asarray(center, dtype=np.float64)
    if len(mesh.faces) != HAND_LIKE_FACES:
        raise AssertionError(f"hand-like mesh has {len(mesh.faces)} faces, expected {HAND_LIKE_FACES}")
    return mesh


def hand_like_mesh(center=(0.0, 0.0, -0.03), dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """`hand_like_trimesh` as tensors: verts (V, 3) metres, faces (1538, 3) long."""
    m = hand_like_trimesh(center)
    return (torch.as_tensor(np.asarray(m.vertices), dtype=dtype, device=device),
            torch.as_tensor(np.asarray(m.faces), dtype=torch.long, device=device))


def ring_of_views(target=(0.0, 0.0, -0.03), n_views: int = 7, distance: float = 0.45,
                  image_size: tuple[int, int] = (256, 256), extent: float = 0.20,
                  fill: float = 0.75) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`n_views` cameras above the pad around `target` (world metres), at
    `distance`, looking at it, with hand-centred intrinsics: a sphere of
    diameter `extent` metres spans `fill` of the shorter image side.

    Returns K (n, 3, 3), R (n, 3, 3), T (n, 3) as float64 arrays (OpenCV)."""
    h, w = image_size
    target = np.asarray(target, dtype=np.float64)
    Ks, Rs, Ts = [], [], []
    for i in range(n_views):
        azimuth = 2 * np.pi * i / n_views + 0.3
        elevation = np.deg2rad(35 + 35 * (i % 3) / 2)  # 35..70 degrees above the pad
        eye = target + distance * np.array([np.cos(elevation) * np.cos(azimuth),
                                            np.cos(elevation) * np.sin(azimuth), -np.sin(elevation)])
        R, T = look_at(eye, target)
        f = fill * min(h, w) * distance / extent
        Ks.append(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]]))
        Rs.append(R)
        Ts.append(T)
    return np.stack(Ks), np.stack(Rs), np.stack(Ts)
