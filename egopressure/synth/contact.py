"""Contact between the simulated hand and the pad: placement, soft-tissue
deformation, the pad's pressure grid and the pressure on the hand's UV map.

- `place_hand`: the translation that puts the gesture's anchor point at its
  target on the pad and the lowest point of the hand *over the device* at the
  intended press depth (> 0: into the pad, the penetration of the undeformed
  mesh; < 0: a hover height). Vertices over the marker frame around the device
  are kept above the frame (no penetration of the rig), vertices beyond it are
  free (a thumb hanging over the edge).
- `deform_on_pad`: the ground-truth surface. Soft tissue flattens against the
  pad: every vertex below the pad surface over the device is moved along its
  (undeformed LBS) normal onto the plane z = 0, and its neighbourhood follows
  with a smooth falloff. The deformation is exactly `displacement x normals`
  (the release's annotation form: vertices = LBS + transl + displacement x
  normals).
- `pressure_grid_kpa`: the pad's reading from the contact: the penetration
  depth of the undeformed mesh over each cell (an orthographic z-buffer from
  below keeping the deepest surface) through a soft-tissue stiffness
  (P = s (6 d + 2 d^2) kPa, d in mm, s the participant's factor), smoothed over
  the contacting area (sigma 0.8 cell).
- `UVPressureSampler`: ground-truth pressure on the hand's 224 x 224 UV map:
  for each texel its surface point on the deformed mesh; where that point lies
  on the pad (within 0.3 mm of the plane, over the sensing area), the pressure
  there.
- `PadSensor`: kPa -> raw counts with mild noise below the noise floor.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
import torch

from egopressure.hand.lbs import HandLayer
from egopressure.hand.model import HandModel
from egopressure.rig.pad import (
    CELL_PITCH_M, GRID_COLS, GRID_ROWS, NOISE_FLOOR_KPA, cell_centres, kpa_to_counts, pad_xy_to_grid,
)
from egopressure.synth.motion import ANCHORS, TrajectorySample
from egopressure.synth.raster import rasterize
from egopressure.synth.scene import DEVICE_THICKNESS_M, over_device, over_frame, over_sensing_area, remap_points

UV_SIZE = 224
"""Side of the pressure UV map, texels."""
FRAME_CLEARANCE_M = 0.0
"""Minimum height of the hand above the marker frame's top, metres (0: it may rest on it)."""
STIFFNESS_KPA = (6.0, 2.0)
"""Soft-tissue stiffness: pressure = a * d + b * d^2 kPa for a penetration d in mm."""


@dataclass(frozen=True)
class HandPose:
    """The posed hand at T times (metres, world frame).

    - `full_pose` (T, 48) rad, `transl` (T, 3), `betas` (10,);
    - `vertices` (T, 778, 3): LBS + transl (undeformed);
    - `normals` (T, 778, 3): unit normals of the LBS mesh;
    - `keypoints` (T, 21, 3).
    """

    full_pose: np.ndarray
    transl: np.ndarray
    betas: np.ndarray
    vertices: np.ndarray
    normals: np.ndarray
    keypoints: np.ndarray


class HandRig:
    """A participant's hand (model + betas) and its batched forward (float64, CPU)."""

    def __init__(self, model: HandModel, betas: np.ndarray):
        self.model = model
        self.layer = HandLayer(model)
        self.betas = np.asarray(betas, dtype=np.float64)

    @property
    def faces(self) -> np.ndarray:
        return np.asarray(self.model.faces, dtype=np.int64)

    def forward(self, full_pose: np.ndarray, transl: np.ndarray | None = None, chunk: int = 256) -> HandPose:
        fp = np.asarray(full_pose, dtype=np.float64).reshape(-1, 48)
        T = len(fp)
        tr = np.zeros((T, 3)) if transl is None else np.asarray(transl, dtype=np.float64).reshape(T, 3)
        vs, ns, ks = [], [], []
        with torch.no_grad():
            for a in range(0, T, chunk):
                b = min(T, a + chunk)
                betas = torch.as_tensor(np.tile(self.betas, (b - a, 1)))
                out = self.layer(betas, torch.as_tensor(fp[a:b]), transl=torch.as_tensor(tr[a:b]))
                vs.append(out.vertices.numpy())
                ns.append(out.normals.numpy())
                ks.append(out.keypoints.numpy())
        return HandPose(fp, tr, self.betas.copy(), np.concatenate(vs), np.concatenate(ns), np.concatenate(ks))

    def deform_on_pad(self, vertices: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """This hand's soft tissue against the pad: `deform_on_pad` (displacement (V,) m along `normals`)."""
        return deform_on_pad(vertices, normals)


def place_hand(hand: HandRig, sample: TrajectorySample, anchor: str) -> HandPose:
    """Solve the translation of every sample (see the module docstring) and
    return the posed, translated (undeformed) hand."""
    fp = sample.full_pose_without_transl
    rest = hand.forward(fp)
    anchor_pt = rest.keypoints[:, list(ANCHORS[anchor])].mean(axis=1)  # (T, 3)
    txy = sample.anchor_xy - anchor_pt[:, :2]
    xy = rest.vertices[..., :2] + txy[:, None, :]
    z = rest.vertices[..., 2]
    dev = over_device(xy)
    frm = over_frame(xy)
    zdev = np.where(dev, z, -np.inf).max(axis=1)
    zfrm = np.where(frm, z, -np.inf).max(axis=1)
    tz_dev = sample.depth - zdev
    tz_frm = (DEVICE_THICKNESS_M - FRAME_CLEARANCE_M) - zfrm
    tz = np.minimum(tz_dev, tz_frm)
    # A hand entirely off the rig hovers relative to the pad plane.
    none = ~np.isfinite(tz)
    tz[none] = sample.depth[none] - z[none].max(axis=1)
    transl = np.concatenate([txy, tz[:, None]], axis=1)
    return HandPose(fp, transl, rest.betas, rest.vertices + transl[:, None, :], rest.normals,
                    rest.keypoints + transl[:, None, :])


def penetration(vertices: np.ndarray) -> np.ndarray:
    """(..., V) metres below the pad surface of vertices (..., V, 3) over the device (0 elsewhere)."""
    return np.where(over_device(vertices[..., :2]) & (vertices[..., 2] > 0), vertices[..., 2], 0.0)


def penetrating_landing(vertices: np.ndarray, normals: np.ndarray, min_normal_z: float = 0.05
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vertices (V, 3) below the pad plane over the device: their indices
    (P,), their depths (P,) metres, and the displacement (P,) metres along
    their `normals` (V, 3) that lands each on the plane: s = -z / n_z, n_z
    clamped to >= `min_normal_z` (0 for a normal facing away from the pad)."""
    pen = penetration(vertices)
    hit = np.flatnonzero(pen > 0)
    depth, nz = pen[hit], normals[hit, 2]
    return hit, depth, np.where(nz > 0, -depth / np.maximum(nz, min_normal_z), 0.0)


def deform_on_pad(vertices: np.ndarray, normals: np.ndarray, falloff_m: float = 0.006,
                  min_normal_z: float = 0.05) -> np.ndarray:
    """Soft-tissue flattening of one hand (V, 3) against the pad: the
    per-vertex displacement (V,) metres along `normals` (V, 3).

    Penetrating vertices (below z = 0 over the device) get s = -z / n_z (they
    land on the plane; n_z clamped to >= `min_normal_z`); others within
    `falloff_m` of them get the most negative of s_u (1 - (r / R)^2)^2 over
    the penetrating vertices u at distance r (a smooth falloff)."""
    s = np.zeros(len(vertices))
    hit, _, s_own = penetrating_landing(vertices, normals, min_normal_z)
    if len(hit) == 0:
        return s
    d = np.linalg.norm(vertices[:, None, :] - vertices[None, hit, :], axis=2)  # (V, P)
    w = np.clip(1.0 - (d / falloff_m) ** 2, 0.0, None) ** 2
    s = np.minimum(0.0, (w * s_own[None, :]).min(axis=1))
    s[hit] = s_own
    return s


_CELLS = cell_centres()[..., :2]  # (105, 185, 2) world xy of the cell centres


def pressure_grid_kpa(vertices: np.ndarray, faces: np.ndarray, stiffness: float = 1.0,
                      smooth_sigma_cells: float = 0.8) -> np.ndarray:
    """The pad's pressure (105, 185) float32 kPa under a hand (V, 3) world metres
    (the undeformed mesh: its penetration drives the pressure)."""
    z = vertices[:, 2]
    if z.max() <= 0:
        return np.zeros((GRID_ROWS, GRID_COLS), np.float32)
    near = (z[faces] > -0.002).any(axis=1)
    f = faces[near]
    col, row = pad_xy_to_grid(vertices[:, 0], vertices[:, 1])
    fr = rasterize(_CELLS, vertices[:, :2], np.stack([col - 0.5, row - 0.5], axis=-1), -z, f, perspective=False)
    pen_mm = np.where(fr.covered, np.maximum(-fr.depth, 0.0), 0.0) * 1000.0
    a, b = STIFFNESS_KPA
    kpa = (stiffness * (a * pen_mm + b * pen_mm ** 2)).astype(np.float32)
    if smooth_sigma_cells > 0 and kpa.any():
        kpa = cv2.GaussianBlur(kpa, (0, 0), smooth_sigma_cells)
    return kpa


def total_force_n(kpa: np.ndarray) -> np.ndarray:
    """Total force (...,) newtons of pressure grids (..., 105, 185) kPa (sensor cell pitch)."""
    return np.asarray(kpa, dtype=np.float64).sum(axis=(-2, -1)) * CELL_PITCH_M ** 2 * 1000.0


@dataclass(frozen=True)
class PadSensor:
    """The Sensel Morph's reading: kPa -> raw counts with mild noise.

    Contacting cells get multiplicative noise (`gain_noise`); every cell may
    read a spurious value below the 0.5 kPa noise floor with probability
    `floor_noise_prob` (uniform in [0.05, 0.45] kPa)."""

    gain_noise: float = 0.02
    floor_noise_prob: float = 0.003

    def read(self, kpa: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(105, 185) kPa -> (105, 185) float32 counts (>= 0)."""
        k = np.asarray(kpa, dtype=np.float64)
        out = k * (1.0 + self.gain_noise * rng.standard_normal(k.shape))
        spur = rng.random(k.shape) < self.floor_noise_prob
        out = np.where(spur & (k < NOISE_FLOOR_KPA), rng.uniform(0.05, 0.9 * NOISE_FLOOR_KPA, k.shape), out)
        return kpa_to_counts(np.maximum(out, 0.0).astype(np.float32))


class UVPressureSampler:
    """Texel -> surface point lookup of a hand model's UV atlas (224 x 224,
    OBJ convention: texel row r, column c has centre u = (c + 0.5) / 224,
    v = 1 - (r + 0.5) / 224)."""

    def __init__(self, model: HandModel, size: int = UV_SIZE):
        if not model.has_uv:
            raise ValueError("hand model has no UV layout: the UV pressure map needs uv_coords and uv_faces")
        self.size = size
        self.faces = np.asarray(model.faces, dtype=np.int64)
        uv = np.asarray(model.uv_coords, dtype=np.float64)
        c, r = np.meshgrid((np.arange(size) + 0.5) / size, np.arange(size) + 0.5)
        samples = np.stack([c, 1.0 - r / size], axis=-1)
        uv_faces = np.asarray(model.uv_faces, dtype=np.int64)
        # One UV position per (face, corner): rasterize the UV triangles as a soup.
        soup = uv[uv_faces].reshape(-1, 2)
        soup_faces = np.arange(len(soup)).reshape(-1, 3)
        out = np.stack([soup[:, 0] * size - 0.5, (1.0 - soup[:, 1]) * size - 0.5], axis=-1)
        fr = rasterize(samples, soup, out, np.zeros(len(soup)), soup_faces, perspective=False, margin=0.5)
        self.texel_mask = fr.covered
        self.texel_face = fr.face[fr.covered].astype(np.int64)
        self.texel_bary = fr.bary[fr.covered].astype(np.float64)

    def surface_points(self, vertices: np.ndarray) -> np.ndarray:
        """(Nt, 3) world points of the covered texels on a mesh (V, 3)."""
        tri = vertices[self.faces[self.texel_face]]  # (Nt, 3, 3)
        return (tri * self.texel_bary[..., None]).sum(axis=1)

    def pressure_uv(self, vertices: np.ndarray, grid_kpa: np.ndarray, contact_tol_m: float = 0.0003) -> np.ndarray:
        """(224, 224) float32 kPa on the UV map of the deformed hand (V, 3)."""
        out = np.zeros((self.size, self.size), np.float32)
        if not grid_kpa.any():
            return out
        p = self.surface_points(vertices)
        on = (p[:, 2] > -contact_tol_m) & over_sensing_area(p[:, :2])
        if on.any():
            col, row = pad_xy_to_grid(p[on, 0], p[on, 1])
            val = remap_points(grid_kpa.astype(np.float32), col - 0.5, row - 0.5, cv2.BORDER_CONSTANT, 0.0)[:, 0]
            flat = out.reshape(-1)
            idx = np.flatnonzero(self.texel_mask.reshape(-1))[on]
            flat[idx] = val
        return out

    @cached_property
    def coverage(self) -> float:
        """Fraction of texels that belong to a triangle."""
        return float(self.texel_mask.mean())


__all__ = [
    "FRAME_CLEARANCE_M", "HandPose", "HandRig", "PadSensor", "STIFFNESS_KPA", "UVPressureSampler", "UV_SIZE",
    "deform_on_pad", "over_device", "over_frame", "over_sensing_area", "penetration", "place_hand",
    "pressure_grid_kpa", "total_force_n",
]
