"""Appearance of the simulated hand and forearm: skin albedo per vertex and the
black hand stocking (a sleeve attached at the wrist).

- Skin: the participant's tone (linear RGB) with slight smooth variation over
  the surface, a lighter and pinker palm, lighter nails, slightly darker
  knuckles. Computed once per participant and hand from the rest pose.
- The sleeve: participants wore a black stocking up to the wrist (paper, Data
  acquisition procedure); MANO cuts at the wrist, so images get a forearm
  tube that starts inside the wrist opening (16-vertex boundary loop) and
  rises toward the elbow, while masks stay hand-only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egopressure.hand import anatomy
from egopressure.hand.mesh import boundary_loops, mesh_graph_laplacian_smooth
from egopressure.hand.model import HandModel
from egopressure.synth.imaging import SLEEVE_ALBEDO, SLEEVE_IR_ALBEDO
from egopressure.synth.raster import vertex_normals
from egopressure.synth.scene import over_device

SKIN_IR_ALBEDO = 0.6
"""IR albedo of skin."""
SLEEVE_LENGTH_M = 0.32
SLEEVE_RINGS = 18


@dataclass(frozen=True)
class HandAppearance:
    """Per-vertex albedo (V, 3) linear RGB and IR albedo (V,) of one hand."""

    albedo: np.ndarray
    ir_albedo: np.ndarray


def _canonical_right(v: np.ndarray, side: str) -> np.ndarray:
    return v * np.array([-1.0, 1.0, 1.0]) if side == "left" else v


def nail_vertices(model: HandModel) -> np.ndarray:
    """(V,) bool: vertices of the five nails, from the rest pose: the dorsal
    side of the distal ~11 mm of each digit."""
    v = _canonical_right(np.asarray(model.v_template, dtype=np.float64), model.side)
    faces = np.asarray(model.faces)
    if model.side == "left":
        faces = faces[:, ::-1]
    n = vertex_normals(v, faces)
    nail = np.zeros(len(v), bool)
    for name, tip_id in zip(anatomy.TIP_ORDER, model.tip_vertex_ids):
        pts = anatomy.digit_points(name)
        axis = pts[3] - pts[2]
        axis /= np.linalg.norm(axis)
        tip = v[int(tip_id)]
        along = (tip - v) @ axis  # distance behind the tip along the digit
        lateral = np.linalg.norm((v - tip) - np.outer((v - tip) @ axis, axis), axis=1)
        dor = anatomy.thumb_nail_normal(axis) if name == "thumb" else np.array([0.0, 1.0, 0.0])
        length = 0.010 if name == "pinky" else 0.012
        nail |= (along > 0.0005) & (along < length) & (lateral < 0.011) & (n @ dor > 0.55)
    return nail


def skin_appearance(model: HandModel, skin_rgb: np.ndarray, rng: np.random.Generator) -> HandAppearance:
    """Per-vertex skin albedo of `model` for a participant's tone `skin_rgb` (3,)."""
    v = _canonical_right(np.asarray(model.v_template, dtype=np.float64), model.side)
    faces = np.asarray(model.faces)
    nrm = vertex_normals(v, faces[:, ::-1] if model.side == "left" else faces)
    V = len(v)
    skin = np.asarray(skin_rgb, dtype=np.float64)
    noise = mesh_graph_laplacian_smooth(rng.normal(size=(V, 1)), faces, iterations=6)[:, 0]
    noise = noise / max(1e-9, np.abs(noise).max())
    palm = np.clip(-nrm[:, 1], 0.0, 1.0)  # palmar side faces -y
    albedo = skin[None, :] * (1.0 + 0.07 * noise[:, None])
    albedo = albedo * (1.0 + 0.10 * palm[:, None]) + palm[:, None] * np.array([0.025, 0.0, 0.0])
    nail = nail_vertices(model)
    albedo[nail] = 0.55 * albedo[nail] + 0.45 * np.array([0.75, 0.58, 0.55])
    ir = SKIN_IR_ALBEDO * (1.0 + 0.05 * noise)
    return HandAppearance(np.clip(albedo, 0, 1).astype(np.float32), ir.astype(np.float32))


class SleeveBuilder:
    """Builds the forearm sleeve of a hand model at any pose: a closed tube of
    `rings` rings of the wrist loop's 16 vertices, capped at the elbow end."""

    def __init__(self, model: HandModel, rings: int = SLEEVE_RINGS, length_m: float = SLEEVE_LENGTH_M):
        loops = boundary_loops(np.asarray(model.faces))
        self.loop = max(loops, key=len)
        self.rings = rings
        self.length = length_m
        L = len(self.loop)
        f = []
        for i in range(rings - 1):
            for j in range(L):
                a, b = i * L + j, i * L + (j + 1) % L
                c, d = a + L, b + L
                f += [(a, b, c), (b, d, c)]
        cap = rings * L
        last = (rings - 1) * L
        f += [(last + j, last + (j + 1) % L, cap) for j in range(L)]
        self.faces = np.array(f, dtype=np.int64)
        self.num_vertices = rings * L + 1
        # The elbow is toward the participant (+y), lower than the head, and out to the hand's side.
        lateral = 0.3 if model.side == "right" else -0.3
        d = np.array([lateral, 0.9, -0.3])  # ~17 deg up: the wrist flexes, the forearm stays low
        self.elbow_dir = d / np.linalg.norm(d)

    def build(self, hand_vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sleeve (vertices (S, 3), faces (Fs, 3), outward) for a posed hand (V, 3) world metres."""
        ring0 = hand_vertices[self.loop]
        c = ring0.mean(axis=0)
        _, _, vt = np.linalg.svd(ring0 - c)
        n = vt[2]
        if (hand_vertices.mean(axis=0) - c) @ n > 0:
            n = -n  # point away from the hand (proximal)
        target = 0.3 * n + self.elbow_dir
        target /= np.linalg.norm(target)
        s = np.linspace(0.0, 1.0, self.rings)
        pts, centre = [], c - 0.003 * n
        offs = ring0 - c
        prev_s = 0.0
        d = n
        for i, si in enumerate(s):
            w = min(1.0, si / 0.2)
            d = (1 - w) * n + w * target
            d /= np.linalg.norm(d)
            centre = centre + d * (si - prev_s) * self.length
            prev_s = si
            o = offs - np.outer(offs @ d, d)
            scale = (0.97 if i == 0 else 1.0) * (1.0 + 0.4 * si)
            pts.append(centre + scale * o)
        verts = np.concatenate(pts + [centre[None, :]])
        # Keep the sleeve above the device (it rests on the pad, it does not sink into it).
        low = over_device(verts[:, :2]) & (verts[:, 2] > -0.0005)
        verts[low, 2] = -0.0005
        faces = self.faces
        L = len(self.loop)
        tube = faces[:-L]
        fn = np.cross(verts[tube[:, 1]] - verts[tube[:, 0]], verts[tube[:, 2]] - verts[tube[:, 0]])
        ring_c = np.repeat(np.stack([p.mean(axis=0) for p in pts]), L, axis=0)
        outward = ((verts[tube[:, 0]] - ring_c[tube[:, 0]]) * fn).sum(axis=1) > 0
        cap = faces[-L:]
        cn = np.cross(verts[cap[:, 1]] - verts[cap[:, 0]], verts[cap[:, 2]] - verts[cap[:, 0]])
        cap_out = (cn @ d).mean() > 0
        tube = tube if outward.mean() >= 0.5 else tube[:, ::-1]
        cap = cap if cap_out else cap[:, ::-1]
        return verts, np.concatenate([tube, cap])


__all__ = ["HandAppearance", "SLEEVE_ALBEDO", "SLEEVE_IR_ALBEDO", "SleeveBuilder", "nail_vertices", "skin_appearance"]
