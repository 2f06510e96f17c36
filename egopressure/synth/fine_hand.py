"""A finer simulated hand that the fitter's 778-vertex model cannot represent exactly.

The rig simulator can render either the fitter's own hand (`HandRig`: the
778-vertex `synthetic_hand` through `egopressure.hand.lbs`) or this one
(`SimConfig.hand_surface = "fine"`). This hand is driven by the same pose
parameters (global orientation, 45-D articulation, betas, translation), but it
differs from the fitter's model in every part that a fit cannot undo:

- **Surface.** One Loop subdivision of the 778-vertex template (even vertices
  keep the template's indices 0..777, the odd vertex of template edge e is
  778 + e), then one crack-free red-green midpoint refinement of the digits'
  distal and middle segments: about 5x the vertices (`FineHand.num_vertices`).
  Every per-vertex quantity of the template (positions, shape blend shapes,
  pose correctives, skinning weights, albedo) maps to the fine mesh through one
  sparse matrix `FineHand.upsample` (Vf, 778).
- **Skeleton.** Bone lengths scaled per phalanx (`BONE_SCALE`, `TIP_SCALE`:
  -9 .. +12 %) and per metacarpal (`METACARPAL_SCALE`: -5 .. +5 %, where each
  finger sits on the palm), the fingers' cross-sections flatter and wider
  (`CROSS_SECTION`), a deeper transverse metacarpal arch (`PALM_ARCH_M`: the
  middle of the palm and the middle and ring MCPs 3 mm dorsal of the
  template's), and the rotation centres of the 15 digit joints moved off the
  fitter's joint centres (`JOINT_OFFSET_M`: 4 mm distal and 4 mm palmar), so a
  flexed finger bends about a different axis.
- **Skinning.** Weights recomputed on the fine mesh with a sharper falloff: the
  template's weights upsampled, raised to `WEIGHT_GAMMA` and renormalised, then
  `WEIGHT_SMOOTH` Laplacian iterations on the fine graph.
- **Detail.** Nails: a plate raised `NAIL_HEIGHT_M` (0.45 mm) along the rest
  normal on the dorsal distal phalanges, with a step 0.3 mm wide at its edges.
  Knuckle creases: grooves `CREASE_DEPTH_M` (0.4 mm) deep, Gaussian
  (sigma `CREASE_SIGMA_M`) across each digit joint on the dorsal and palmar sides.
- **Soft tissue.** `FineHandRig.deform_on_pad`: vertices below the pad plane
  z = 0 are moved along their normal onto the plane, their neighbours follow
  with a smooth falloff, and the displaced tissue bulges outward in a ring
  around the contact patch (`BULGE_GAIN`, `BULGE_RADIUS_M`), never through
  the pad.

How large the mismatch is, and why it is still a plausible hand. The fitter's
model, fitted from the true driving parameters to this surface, stays 1.2 mm
(mean two-way surface distance, 1.19 mm at 1000 steps) away from it
(`egopressure.synth.representation_floor`, `benchmarks/hand_floor.py`): its
10 shape components cannot follow this hand's phalanx and metacarpal
proportions, palm arch, finger cross-sections and tissue. The differences are
chosen within what differs between people (our judgement; not fitted to
measured hands): relative phalanx and metacarpal lengths of up to about
+-10 % and +-5 % (finger length ratios such as 2D:4D differ between people by
a few per cent); a transverse palm arch a few mm deeper; flexion axes in the
heads of the proximal bones, millimetres from the joint centres a regressor
puts between the creases; nails about 0.5 mm proud; mm-scale creases and
flexion bunching. The least conservative choice is `CROSS_SECTION`: on the
round template it makes the fingers about 1.55 times as wide as deep.
No phalanx or metacarpal is scaled by more than 12 %, no whole digit (MCP to
tip) by more than 5 %; each rotation centre sits 5.7 mm from its scaled
joint, and with the scaling the digit joints end up 1.6 - 13.5 mm from the
fitter's joint centres at zero betas (tests/synth/test_fine_hand.py); a fit
absorbs part of that with its betas and pose, which is what the floor
measures. The keypoints differ too: after that fit the fitter's keypoints
are still about 5.5 mm (MPJPE) and 4.4 mm (tips, its tip vertices vs the
nail-tip points) from this hand's, a floor of the QA's keypoint errors on a
fine session (`FloorResult.mpjpe_mm`, `tips_mm`).

Ground truth (`FineHandRig.forward`): 21 keypoints in the platform's release
order (0 wrist; 1-4 thumb; 5-8 index; 9-12 middle; 13-16 ring; 17-20 pinky),
the 16 joints being this hand's own posed rotation centres and the 5 tips its
nail-tip points: one documented fine vertex per digit at the centre of the
nail's front (free) edge (`FineHand.nail_tip_ids`, order thumb, index, middle,
ring, pinky), the point the paper's annotators click.

World frame as in `egopressure.synth.scene`: metres, +z down through the pad,
pad plane z = 0. Everything is deterministic (no random draw).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial import cKDTree

from egopressure.hand import anatomy
from egopressure.hand.lbs import _tree_levels, batch_rigid_transform, batch_rodrigues
from egopressure.hand.mesh import boundary_edges, mesh_graph_laplacian_smooth
from egopressure.hand.model import HandModel
from egopressure.synth.contact import HandPose, UVPressureSampler, penetrating_landing
from egopressure.synth.raster import vertex_normals
from egopressure.synth.scene import over_device

BONE_SCALE: dict[int, float] = {
    1: 1.00, 2: 1.10, 3: 0.91,     # index: proximal, middle, distal phalanx
    4: 1.04, 5: 0.91, 6: 1.10,     # middle
    7: 0.95, 8: 1.12, 9: 0.92,     # pinky
    10: 1.01, 11: 0.91, 12: 1.10,  # ring
    13: 1.00, 14: 1.09, 15: 0.91,  # thumb: metacarpal, proximal, distal
}
"""Length factor of the bone that ends at joint j (MANO order); the root's bones to the MCPs/CMC are unchanged."""
TIP_SCALE: dict[str, float] = {"thumb": 1.10, "index": 1.09, "middle": 0.91, "ring": 1.09, "pinky": 0.92}
"""Length factor of each distal phalanx (last joint -> tip)."""
METACARPAL_SCALE: dict[int, float] = {1: 1.05, 4: 0.97, 7: 0.95, 10: 1.04, 13: 1.00}
"""Length factor of the root's bone to each digit's first joint (index, middle, pinky, ring MCP; thumb CMC):
where each finger sits on the palm."""
CROSS_SECTION = (0.76, 1.18)
"""(dorsal-palmar, lateral) scale of the fingers' and thumb's cross-sections about their bone axes."""
PALM_ARCH_M = 0.003
"""Transverse metacarpal arch deeper than the template's: the palm (its root-weighted tissue, and the
middle and ring MCP joints with their fingers) is raised dorsally by this much on the line between the
index and pinky MCPs, falling off as 1 - s^2 to zero at them (s: position across that line), m."""
JOINT_OFFSET_M = (0.004, -0.004)
"""Rotation centre of every digit joint relative to the fitter's joint centre: (distal along the bone, dorsal), m."""
WEIGHT_GAMMA = 2.5
"""Skinning weights: the template's, upsampled, raised to this power and renormalised (> 1: sharper blends)."""
WEIGHT_SMOOTH = 2
"""Laplacian smoothing iterations of the recomputed weights on the fine mesh."""
POSEDIRS_SCALE = 0.0
"""Factor of the template's pose correctives on this hand (0: its tissue follows plain LBS of its own weights)."""
NAIL_HEIGHT_M = 0.00045
"""Height of the nail plate above the skin, m."""
NAIL_STEP_M = 0.0003
"""Width of the nail plate's stepped edge, m."""
NAIL_FRONT_M = 0.0012
"""Distance of the nail's front (free) edge behind the digit's apex along the digit, m."""
NAIL_LENGTH_M: dict[str, float] = {"thumb": 0.012, "index": 0.011, "middle": 0.0115, "ring": 0.011, "pinky": 0.009}
"""Nail length along the digit, m."""
NAIL_HALF_WIDTH_M: dict[str, float] = {"thumb": 0.0065, "index": 0.0055, "middle": 0.0058, "ring": 0.0055,
                                       "pinky": 0.0047}
"""Half the nail's width, m."""
CREASE_DEPTH_M = 0.0004
"""Depth of the knuckle creases, m."""
CREASE_SIGMA_M = 0.0012
"""Gaussian half-width of a crease across its joint, m."""
TISSUE_RELIEF_M = {"thenar": 0.0035, "hypothenar": 0.0025, "palm_hollow": -0.0030, "palm_pads": 0.0020,
                   "finger_pads": 0.0018, "knuckles": 0.0022}
"""Soft-tissue relief of the rest surface that the template lacks, m along the normal (Gaussian blobs,
`FineHand._tissue_relief`): fuller thenar and hypothenar eminences, a deeper central palmar hollow, pads
under the MCP joints and on every phalanx, prominent dorsal MCP heads."""
BUNCH_M_PER_RAD = 0.0060
"""Pose-dependent soft tissue: the palmar skin of a flexed digit joint bunches up outward by this much per
radian of the joint's rotation (Gaussian band of width `BUNCH_SIGMA_M` across the joint), m/rad."""
BUNCH_SIGMA_M = 0.005
FLATTEN_FALLOFF_M = 0.006
"""Radius over which the neighbours of a flattened vertex follow it, m."""
BULGE_RADIUS_M = 0.008
"""Radius of the ring in which displaced tissue bulges around the contact patch, m."""
BULGE_GAIN = 0.35
"""Peak bulge as a fraction of the deepest nearby penetration."""


# -- subdivision as sparse matrices ---------------------------------------------------------


def _face_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges (E, 2) sorted, and (F, 3) the edge of each face side (v0v1, v1v2, v2v0)."""
    F = len(faces)
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    edges, inv = np.unique(e, axis=0, return_inverse=True)
    return edges, inv.reshape(3, F).T


def loop_subdivision(faces: np.ndarray, num_vertices: int) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
    """One Loop subdivision (with the boundary rules) of a triangle mesh.

    Returns (S (V + E, V) sparse, new faces (4F, 3), face_edges (F, 3)): new
    vertex positions are `S @ old`; even vertices keep their indices, the odd
    vertex of edge e (`_face_edges` order) is `num_vertices + e`; the winding
    is kept."""
    faces = np.asarray(faces, np.int64)
    V = num_vertices
    edges, fe = _face_edges(faces)
    E = len(edges)
    opp = np.stack([faces[:, 2], faces[:, 0], faces[:, 1]], axis=1)  # vertex opposite each face side
    count = np.bincount(fe.ravel(), minlength=E)
    rows, cols, vals = [], [], []
    # Odd vertices.
    inner = count == 2
    ei = np.arange(E)
    for k in (0, 1):
        rows.append(V + ei)
        cols.append(edges[:, k])
        vals.append(np.where(inner, 3 / 8, 1 / 2))
    rows.append(V + fe.ravel())
    cols.append(opp.ravel())
    vals.append(np.where(inner[fe.ravel()], 1 / 8, 0.0))
    # Even vertices.
    bnd = np.zeros(V, bool)
    bnd_edges = edges[count == 1]
    bnd[bnd_edges.ravel()] = True
    val = np.bincount(edges.ravel(), minlength=V).astype(np.float64)
    beta = (5 / 8 - (3 / 8 + 0.25 * np.cos(2 * np.pi / np.maximum(val, 3))) ** 2) / np.maximum(val, 1)
    ia = edges[:, 0], edges[:, 1]
    for a, b in (ia, ia[::-1]):
        interior = ~bnd[a]
        rows.append(a[interior])
        cols.append(b[interior])
        vals.append(beta[a[interior]])
    for a, b in ((bnd_edges[:, 0], bnd_edges[:, 1]), (bnd_edges[:, 1], bnd_edges[:, 0])):
        rows.append(a)
        cols.append(b)
        vals.append(np.full(len(a), 1 / 8))
    rows.append(np.arange(V))
    cols.append(np.arange(V))
    vals.append(np.where(bnd, 3 / 4, 1.0 - val * beta))
    S = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(V + E, V))
    m01, m12, m20 = (V + fe[:, k] for k in range(3))
    a, b, c = faces.T
    new = np.concatenate([np.stack(t, axis=1) for t in
                          ((a, m01, m20), (m01, b, m12), (m20, m12, c), (m01, m12, m20))])
    return S, new, fe


def red_green_refinement(faces: np.ndarray, num_vertices: int, red: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Crack-free midpoint refinement of the faces marked `red` (F,) bool.

    Red faces split in four; a face with two or more split edges turns red
    (repeated until stable); a face with one split edge is bisected (green).
    Returns (R (V + n_mid, V) sparse: old vertices kept, midpoints appended;
    new faces)."""
    faces = np.asarray(faces, np.int64)
    V = num_vertices
    edges, fe = _face_edges(faces)
    red = np.asarray(red, bool).copy()
    while True:
        split = np.zeros(len(edges), bool)
        split[fe[red].ravel()] = True
        cnt = split[fe].sum(axis=1)
        grown = red | (cnt >= 2)
        if (grown == red).all():
            break
        red = grown
    mid = np.full(len(edges), -1, np.int64)
    n_mid = int(split.sum())
    mid[split] = V + np.arange(n_mid)
    rows = np.concatenate([np.arange(V), np.repeat(V + np.arange(n_mid), 2)])
    cols = np.concatenate([np.arange(V), edges[split].ravel()])
    vals = np.concatenate([np.ones(V), np.full(2 * n_mid, 0.5)])
    R = sp.csr_matrix((vals, (rows, cols)), shape=(V + n_mid, V))
    out = [faces[cnt == 0]]
    a, b, c = faces[red].T
    m01, m12, m20 = (mid[fe[red][:, k]] for k in range(3))
    out += [np.stack(t, axis=1) for t in ((a, m01, m20), (m01, b, m12), (m20, m12, c), (m01, m12, m20))]
    green = np.flatnonzero(cnt == 1)
    k = split[fe[green]].argmax(axis=1)  # which side is split
    f = faces[green]
    r = np.arange(len(green))
    a, b, c = f[r, k], f[r, (k + 1) % 3], f[r, (k + 2) % 3]
    m = mid[fe[green, k]]
    out += [np.stack([a, m, c], axis=1), np.stack([m, b, c], axis=1)]
    return R, np.concatenate(out)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# -- the fine hand ---------------------------------------------------------------------------


class _PalmArch:
    """`PALM_ARCH_M`'s dorsal lift of points in the model's canonical frame (+y dorsal on both sides)."""

    def __init__(self, joints: np.ndarray):
        a, b = joints[1], joints[7]  # index and pinky MCP
        self.centre = 0.5 * (a + b)
        self.half = 0.5 * float(np.linalg.norm(b - a))
        self.across = (b - a) / (2 * self.half)

    def lift(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) displacement, m."""
        s = ((points - self.centre) @ self.across) / self.half
        return (PALM_ARCH_M * np.clip(1.0 - s * s, 0.0, None))[:, None] * np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class FineRest:
    """The fine hand's rest state for one shape (metres, the model's canonical frame).

    - `vertices` (Vf, 3): rest surface (retargeted skeleton, nails and creases);
    - `joints` (16, 3): the fitter model's joint centres for these betas;
    - `scaled_joints` (16, 3): the joints after this hand's bone scaling;
    - `centres` (16, 3): this hand's rotation centres (scaled joints + offsets);
    - `nail` (Vf,) in [0, 1]: nail-plate mask; `crease` (Vf,) m: crease depth (>= 0);
    - `bunch` (15, Vf, 3): see the field.
    """

    vertices: np.ndarray
    joints: np.ndarray
    scaled_joints: np.ndarray
    centres: np.ndarray
    nail: np.ndarray
    crease: np.ndarray
    bunch: np.ndarray
    """(15, Vf, 3) m per radian: tissue bunching of joints 1..15 (`BUNCH_M_PER_RAD`), in the rest frame."""


class FineHand:
    """The fine surface and its own skeleton, built from a 778-vertex `HandModel`
    (its template, shape blend shapes, pose correctives and weights are the
    starting point; see the module docstring for what differs)."""

    def __init__(self, model: HandModel):
        self.model = model
        self.side = model.side
        V0 = model.num_vertices
        S, faces1, fe = loop_subdivision(np.asarray(model.faces), V0)
        self.num_loop_vertices = S.shape[0]
        self._face_edges = fe
        W1 = S @ np.asarray(model.weights, np.float64)
        distal = [anatomy.DIGIT_JOINTS[d][k] for d in anatomy.DIGITS for k in (2,)]
        v1 = S @ np.asarray(model.v_template, np.float64)
        fn = np.cross(v1[faces1[:, 1]] - v1[faces1[:, 0]], v1[faces1[:, 2]] - v1[faces1[:, 0]])
        dorsal = fn[:, 1] / np.maximum(np.linalg.norm(fn, axis=1), 1e-20) > 0.3  # +y is dorsal on both sides
        red = (W1[faces1][:, :, distal].sum(axis=2).min(axis=1) > 0.5) & dorsal  # the nail beds
        R, faces = red_green_refinement(faces1, S.shape[0], red)
        self.upsample: sp.csr_matrix = (R @ S).tocsr()
        """(Vf, 778) sparse: template quantities -> fine vertices."""
        self.faces = faces
        """(Ff, 3) int64, counter-clockwise seen from outside."""
        self.num_vertices = self.upsample.shape[0]
        U = self.upsample
        w = np.clip(U @ np.asarray(model.weights, np.float64), 0.0, None) ** WEIGHT_GAMMA
        w /= w.sum(axis=1, keepdims=True)
        w = mesh_graph_laplacian_smooth(w, faces, WEIGHT_SMOOTH)
        self.weights = w / w.sum(axis=1, keepdims=True)
        """(Vf, 16) skinning weights, rows sum to 1."""
        v = self.num_vertices
        pd = np.asarray(model.posedirs, np.float64).reshape(V0, -1)
        self.posedirs = POSEDIRS_SCALE * (U @ pd).reshape(v, 3, -1)
        """(Vf, 3, 135) pose correctives: the template's, upsampled, times POSEDIRS_SCALE."""
        self.parents = np.asarray(model.parents, np.int64)
        rest0 = self.rest(np.zeros(model.num_betas))
        self.nail_tip_ids = self._nail_tips(rest0)
        """(5,) fine vertex per digit at the centre of the nail's front edge (thumb, index, middle, ring, pinky)."""

    # -- geometry of the digits ----------------------------------------------------------
    def _mirror(self, x: np.ndarray) -> np.ndarray:
        return x * np.array([-1.0, 1.0, 1.0]) if self.side == "left" else x

    def _frames(self, joints: np.ndarray, tips: np.ndarray) -> np.ndarray:
        """(16, 3, 3) rows (a, lat, dor) of each digit joint's bone in the model's frame (row 0 identity)."""
        fr = np.zeros((16, 3, 3))
        fr[0] = np.eye(3)
        for ti, name in enumerate(anatomy.TIP_ORDER):
            js = anatomy.DIGIT_JOINTS[name]
            pts = [joints[j] for j in js] + [tips[ti]]
            for k, j in enumerate(js):
                a = pts[k + 1] - pts[k]
                a /= np.linalg.norm(a)
                if name == "thumb":
                    dor = self._mirror(anatomy.thumb_nail_normal(self._mirror(a)))
                else:
                    dor = np.array([0.0, 1.0, 0.0]) - a * a[1]
                    dor /= np.linalg.norm(dor)
                fr[j] = np.stack([a, np.cross(dor, a), dor])
        return fr

    def rest(self, betas: np.ndarray, details: bool = True) -> FineRest:
        """The rest state (`FineRest`) for betas (10,); `details` False leaves out
        the nails, creases and tissue relief (for measuring them)."""
        m = self.model
        betas = np.asarray(betas, np.float64)
        if betas.shape != (m.num_betas,):
            raise ValueError(f"betas must have shape ({m.num_betas},), got {betas.shape}")
        v0 = np.asarray(m.v_template, np.float64) + np.asarray(m.shapedirs, np.float64) @ betas
        J = np.asarray(m.J_regressor, np.float64) @ v0
        v = self.upsample @ v0
        tips = v[np.asarray(m.tip_vertex_ids)]  # even vertices keep the template's ids
        fr = self._frames(J, tips)
        W = self.weights
        # Bone scaling along the chain; the tissue of each segment stretches with it.
        Js = J.copy()
        arch = _PalmArch(J)
        for j in range(1, 16):
            p = self.parents[j]
            s = BONE_SCALE.get(j, 1.0) if p != 0 else METACARPAL_SCALE.get(j, 1.0)
            Js[j] = Js[p] + s * (J[j] - J[p]) + (arch.lift(J[j][None])[0] if p == 0 and j != 13 else 0.0)
        shift = W @ (Js - J)
        stretch = np.zeros_like(v)
        section = np.zeros_like(v)
        for ti, name in enumerate(anatomy.TIP_ORDER):
            js = anatomy.DIGIT_JOINTS[name]
            ends = [J[j] for j in js[1:]] + [tips[ti]]
            scales = [BONE_SCALE[j] for j in js[1:]] + [TIP_SCALE[name]]
            for j, end, s in zip(js, ends, scales):
                a, lat, dor = fr[j]
                L = float(np.linalg.norm(end - J[j]))
                d = v - J[j]
                t = np.clip(d @ a, 0.0, L)
                stretch += W[:, j:j + 1] * ((s - 1.0) * t)[:, None] * a
                section += W[:, j:j + 1] * (((CROSS_SECTION[0] - 1.0) * (d @ dor))[:, None] * dor
                                            + ((CROSS_SECTION[1] - 1.0) * (d @ lat))[:, None] * lat)
        v = v + shift + stretch + section + W[:, :1] * arch.lift(v)
        centres = Js.copy()
        for j in range(1, 16):
            a, _, dor = fr[j]
            centres[j] = Js[j] + JOINT_OFFSET_M[0] * a + JOINT_OFFSET_M[1] * dor
        n = vertex_normals(v, self.faces)
        tips_s = v[np.asarray(m.tip_vertex_ids)]
        nail = np.zeros(len(v))
        crease = np.zeros(len(v))
        for ti, name in enumerate(anatomy.TIP_ORDER):
            js = anatomy.DIGIT_JOINTS[name]
            a, _, dor = fr[js[2]]
            rel = v - tips_s[ti]
            along = -(rel @ a)  # distance behind the apex
            lateral = np.linalg.norm(rel - np.outer(rel @ a, a), axis=1)
            front, L, hw = NAIL_FRONT_M, NAIL_LENGTH_M[name], NAIL_HALF_WIDTH_M[name]
            plate = (_smoothstep((along - front) / NAIL_STEP_M + 0.5) * _smoothstep((front + L - along) / NAIL_STEP_M + 0.5)
                     * _smoothstep((hw - lateral) / NAIL_STEP_M + 0.5) * _smoothstep((n @ dor - 0.35) / 0.2))
            nail = np.maximum(nail, plate)
            digit_w = W[:, list(js)].sum(axis=1)
            for j in js:
                a_j, _, dor_j = fr[j]
                u = (v - Js[j]) @ a_j
                facing = _smoothstep((np.abs(n @ dor_j) - 0.4) / 0.3)
                crease = np.maximum(crease, CREASE_DEPTH_M * np.exp(-0.5 * (u / CREASE_SIGMA_M) ** 2) * facing
                                    * _smoothstep((digit_w - 0.3) / 0.4))
        relief = self._tissue_relief(v, n, Js, fr)
        if details:
            v = v + (NAIL_HEIGHT_M * nail - crease + relief)[:, None] * n
        bunch = np.zeros((15, len(v), 3))
        palmar = _smoothstep((-(n[:, None, :] * fr[1:, 2][None]).sum(-1) - 0.2) / 0.4)  # (Vf, 15)
        for j in range(1, 16):
            u = (v - centres[j]) @ fr[j][0]
            digit = W[:, [k for k in range(1, 16) if k == j or self.parents[k] == j or self.parents[j] == k]].sum(1)
            band = np.exp(-0.5 * (u / BUNCH_SIGMA_M) ** 2) * palmar[:, j - 1] * _smoothstep(digit / 0.5)
            bunch[j - 1] = BUNCH_M_PER_RAD * band[:, None] * n
        return FineRest(v, J, Js, centres, nail, crease, bunch)

    def _tissue_relief(self, v: np.ndarray, n: np.ndarray, J: np.ndarray, fr: np.ndarray) -> np.ndarray:
        """(Vf,) m along the normals: `TISSUE_RELIEF_M`'s blobs on the palmar (or dorsal) side."""
        palmar = _smoothstep((-n[:, 1] - 0.2) / 0.4)
        dorsal = _smoothstep((n[:, 1] - 0.2) / 0.4)
        ulnar = np.array([0.0, 0.0, -1.0])  # +z is radial on both sides

        def blob(c, sigma):
            return np.exp(-0.5 * ((v - c) ** 2).sum(axis=1) / sigma ** 2)

        r = TISSUE_RELIEF_M
        out = r["thenar"] * palmar * blob(0.4 * J[13] + 0.6 * J[14], 0.010)
        out += r["hypothenar"] * palmar * blob(0.55 * J[0] + 0.45 * J[7] + 0.012 * ulnar, 0.011)
        out += r["palm_hollow"] * palmar * blob(0.45 * J[0] + 0.55 * J[4], 0.012)
        for name in ("index", "middle", "ring", "pinky"):
            js = anatomy.DIGIT_JOINTS[name]
            a = fr[js[0]][0]
            out += r["palm_pads"] * palmar * blob(J[js[0]] - 0.007 * a, 0.006)
            out += r["knuckles"] * dorsal * blob(J[js[0]], 0.005)
        for name in anatomy.TIP_ORDER:
            js = anatomy.DIGIT_JOINTS[name]
            for j, k in zip(js[1:], js[2:] + (None,)):
                end = J[k] if k is not None else J[j] + 0.018 * fr[j][0]
                mid = 0.5 * (J[j] + end)
                out += r["finger_pads"] * palmar * blob(mid, 0.25 * float(np.linalg.norm(end - J[j])))
        return out

    def _nail_tips(self, rest: FineRest) -> np.ndarray:
        """The nail-tip vertex of each digit: on the nail plate (mask >= 0.5), nearest to the
        centre of its front edge (NAIL_FRONT_M behind the apex, on the digit's midline)."""
        v = rest.vertices
        tips = v[np.asarray(self.model.tip_vertex_ids)]
        fr = self._frames(rest.joints, tips)
        out = []
        for ti, name in enumerate(anatomy.TIP_ORDER):
            a = fr[anatomy.DIGIT_JOINTS[name][2]][0]
            rel = v - tips[ti]
            along = -(rel @ a)
            lateral = np.linalg.norm(rel - np.outer(rel @ a, a), axis=1)
            cost = np.where(rest.nail >= 0.5, (along - NAIL_FRONT_M) ** 2 + lateral ** 2, np.inf)
            if not np.isfinite(cost).any():
                raise RuntimeError(f"fine hand: no nail plate on the {name}")
            out.append(int(np.argmin(cost)))
        return np.array(out, np.int64)

    # -- correspondences to the template ---------------------------------------------------
    def upsample_attribute(self, values: np.ndarray) -> np.ndarray:
        """A per-template-vertex attribute (778, ...) on the fine vertices (Vf, ...)."""
        a = np.asarray(values, np.float64)
        return (self.upsample @ a.reshape(len(a), -1)).reshape((self.num_vertices,) + a.shape[1:])

    def texel_triangles(self, face: np.ndarray, bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points given on template faces (N,) with barycentrics (N, 3) as
        (fine-vertex triangles (N, 3), barycentrics (N, 3)) on the Loop level
        (the red-green midpoints only refine those triangles)."""
        f = np.asarray(self.model.faces, np.int64)[face]
        m = self.model.num_vertices + self._face_edges[face]  # m01, m12, m20
        b = np.asarray(bary, np.float64)
        tri = np.stack([m[:, 0], m[:, 1], m[:, 2]], axis=1)
        nb = np.stack([1 - 2 * b[:, 2], 1 - 2 * b[:, 0], 1 - 2 * b[:, 1]], axis=1)
        corner = b.argmax(axis=1)
        for k, (t, bb) in enumerate((
                (np.stack([f[:, 0], m[:, 0], m[:, 2]], 1), np.stack([2 * b[:, 0] - 1, 2 * b[:, 1], 2 * b[:, 2]], 1)),
                (np.stack([m[:, 0], f[:, 1], m[:, 1]], 1), np.stack([2 * b[:, 0], 2 * b[:, 1] - 1, 2 * b[:, 2]], 1)),
                (np.stack([m[:, 2], m[:, 1], f[:, 2]], 1), np.stack([2 * b[:, 0], 2 * b[:, 1], 2 * b[:, 2] - 1], 1)))):
            sel = (corner == k) & (b[:, k] >= 0.5)
            tri[sel], nb[sel] = t[sel], bb[sel]
        return tri, np.clip(nb, 0.0, 1.0)

    @cached_property
    def boundary_vertices(self) -> np.ndarray:
        """Fine vertices on the wrist opening."""
        return np.unique(boundary_edges(self.faces))


@dataclass
class _Posed:
    vertices: np.ndarray
    centres: np.ndarray


class FineHandRig:
    """A participant's fine hand (`FineHand` + betas): the simulator's
    drop-in for `egopressure.synth.contact.HandRig` (float64, CPU).

    `forward` returns a `HandPose` whose vertices (T, Vf, 3) and normals are
    the fine surface's and whose keypoints (T, 21, 3) are this hand's own:
    posed rotation centres and nail-tip vertices."""

    def __init__(self, hand: FineHand, betas: np.ndarray):
        self.hand = hand
        self.betas = np.asarray(betas, dtype=np.float64)
        self.rest_state = hand.rest(self.betas)
        self._levels = tuple((torch.as_tensor(lv), torch.as_tensor(hand.parents[lv]))
                             for lv in _tree_levels(hand.parents))
        self._t = {
            "v": torch.as_tensor(self.rest_state.vertices),
            "J": torch.as_tensor(self.rest_state.centres),
            "W": torch.as_tensor(hand.weights),
            "P": torch.as_tensor(hand.posedirs.reshape(hand.num_vertices * 3, -1).T.copy()),
            "bunch": torch.as_tensor(self.rest_state.bunch.reshape(15, -1)),
            "parents": torch.as_tensor(hand.parents.copy()),
        }

    @property
    def faces(self) -> np.ndarray:
        return self.hand.faces

    def _lbs(self, full_pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t = self._t
        B = full_pose.shape[0]
        rot = batch_rodrigues(full_pose.reshape(-1, 3)).view(B, -1, 3, 3)
        eye = torch.eye(3, dtype=rot.dtype)
        angle = full_pose.reshape(B, -1, 3)[:, 1:].norm(dim=-1)  # (B, 15) rad
        v_posed = t["v"] + ((rot[:, 1:] - eye).reshape(B, -1) @ t["P"] + angle @ t["bunch"]).view(B, -1, 3)
        posed, rel = batch_rigid_transform(rot, t["J"].expand(B, -1, -1), t["parents"], self._levels)
        tf = (t["W"] @ rel.reshape(B, -1, 12)).view(B, -1, 3, 4)
        return (tf[..., :3] @ v_posed.unsqueeze(-1)).squeeze(-1) + tf[..., 3], posed

    def forward(self, full_pose: np.ndarray, transl: np.ndarray | None = None, chunk: int = 64) -> HandPose:
        """The posed fine hand: full_pose (T, 48) rad, transl (T, 3) m (None: 0)."""
        fp = np.asarray(full_pose, dtype=np.float64).reshape(-1, 48)
        T = len(fp)
        tr = np.zeros((T, 3)) if transl is None else np.asarray(transl, dtype=np.float64).reshape(T, 3)
        vs, ks = [], []
        tips = self.hand.nail_tip_ids
        with torch.no_grad():
            for a in range(0, T, chunk):
                v, j = self._lbs(torch.as_tensor(fp[a:a + chunk]))
                v = v.numpy() + tr[a:a + chunk, None]
                j = j.numpy() + tr[a:a + chunk, None]
                vs.append(v)
                ks.append(np.concatenate([j, v[:, tips]], axis=1)[:, anatomy.KEYPOINT_ORDER])
        verts = np.concatenate(vs) if vs else np.zeros((0, self.hand.num_vertices, 3))
        normals = np.stack([vertex_normals(v, self.faces) for v in verts]) if T else verts.copy()
        return HandPose(fp, tr, self.betas.copy(), verts, normals, np.concatenate(ks) if ks else np.zeros((0, 21, 3)))

    def deform_on_pad(self, vertices: np.ndarray, normals: np.ndarray, min_normal_z: float = 0.05) -> np.ndarray:
        """Soft tissue of the fine hand (V, 3) against the pad: displacement (V,) m along `normals`.

        Penetrating vertices (below z = 0 over the device) land on the plane
        (s = -z / n_z, n_z clamped to >= `min_normal_z`); a vertex within
        FLATTEN_FALLOFF_M of them follows with the most negative
        s_u (1 - (r / R)^2)^2; the displaced tissue bulges outward by
        BULGE_GAIN * pen_u * 4 q (1 - q) (q = r / BULGE_RADIUS_M), the largest
        over the contact vertices u, zero at the patch and at the radius. No
        vertex is moved through the plane."""
        s = np.zeros(len(vertices))
        hit, depth, s_own = penetrating_landing(vertices, normals, min_normal_z)
        if len(hit) == 0:
            return s
        tree = cKDTree(vertices[hit])
        D = tree.sparse_distance_matrix(cKDTree(vertices), max(FLATTEN_FALLOFF_M, BULGE_RADIUS_M),
                                        output_type="coo_matrix")
        u, w_, r = D.row, D.col, D.data  # contact vertex, any vertex, distance
        follow = np.zeros(len(vertices))
        near = r < FLATTEN_FALLOFF_M
        np.minimum.at(follow, w_[near], (np.clip(1 - (r[near] / FLATTEN_FALLOFF_M) ** 2, 0, None) ** 2) * s_own[u[near]])
        q = r / BULGE_RADIUS_M
        bulge = np.zeros(len(vertices))
        np.maximum.at(bulge, w_, BULGE_GAIN * depth[u] * np.clip(4 * q * (1 - q), 0, None))
        s = follow + bulge
        s[hit] = s_own
        # Never through the pad: cap the motion of downward-facing vertices at the plane.
        z, n_z = vertices[:, 2], normals[:, 2]
        over = over_device(vertices[:, :2])
        cap = np.where(n_z > 1e-6, -z / np.maximum(n_z, 1e-6), np.inf)
        s = np.where(over & (n_z > 1e-6) & (z + s * n_z > 0), np.minimum(s, cap), s)
        return s


class FineUVPressureSampler(UVPressureSampler):
    """The hand's 224 x 224 UV pressure map (the template's UV atlas) sampled on the fine surface:
    each texel's template (face, barycentrics) mapped to its fine triangle (`FineHand.texel_triangles`)."""

    def __init__(self, hand: FineHand):
        super().__init__(hand.model)
        tri, bary = hand.texel_triangles(self.texel_face, self.texel_bary)
        self.faces = tri
        self.texel_face = np.arange(len(tri))
        self.texel_bary = bary


def fine_hand_assets(assets: dict, model: HandModel, betas: np.ndarray, hand: FineHand | None = None) -> dict:
    """The simulator's per-hand assets (`session._Participant.hands[side]`:
    rig, appearance, sleeve, uv) switched to the fine surface. The rig is a
    `FineHandRig`; the appearance is the template's upsampled; the sleeve
    builder reads the wrist loop's template ids, which are the fine mesh's
    even vertices; the UV sampler is a `FineUVPressureSampler`. The fitter's
    rig stays as "fitter_rig" (for the ground truth's `mesh/` stand-in)."""
    from egopressure.synth.appearance import HandAppearance

    hand = hand or fine_hand_of(model)
    app = assets["appearance"]
    out = dict(assets)
    out["fitter_rig"] = assets["rig"]
    out["rig"] = FineHandRig(hand, betas)
    out["appearance"] = HandAppearance(hand.upsample_attribute(app.albedo).astype(np.float32),
                                       hand.upsample_attribute(app.ir_albedo).astype(np.float32))
    out["uv"] = FineUVPressureSampler(hand)
    return out


def groundtruth_groups(hand: HandPose, deformed: np.ndarray, displacement: np.ndarray,
                       assets: dict) -> tuple[dict, dict]:
    """The ground truth's `mesh/` and `surface/` groups of a sequence rendered with the fine hand.

    `hand`: the fine hand posed at every trigger pulse (`FineHandRig.forward`
    + placement), `deformed` (K, Vf, 3) and `displacement` (K, Vf) its
    deformed surface; `assets` from `fine_hand_assets`. `mesh/` is the
    fitter's model at the same driving parameters (betas, full pose,
    translation) with its own tissue flattening (the layout of a "fitter"
    session, for code that needs 778 vertices, e.g. `synth.gt_store`);
    `surface/` the fine truth (see `egopressure.synth.groundtruth`)."""
    fitter = assets["fitter_rig"]
    rig: FineHandRig = assets["rig"]
    stand = fitter.forward(hand.full_pose, hand.transl)
    disp = np.stack([fitter.deform_on_pad(v, n) for v, n in zip(stand.vertices, stand.normals)])
    mesh = {
        "vertices": (stand.vertices + disp[..., None] * stand.normals).astype(np.float32),
        "displacement": disp.astype(np.float32), "normals": stand.normals.astype(np.float32),
        "keypoints": stand.keypoints.astype(np.float32), "faces": fitter.faces,
    }
    keypoints = hand.keypoints.copy()
    keypoints[:, [4, 8, 12, 16, 20]] = np.asarray(deformed)[:, rig.hand.nail_tip_ids]  # tips on the deformed surface
    surface = {
        "vertices": np.asarray(deformed, np.float32), "displacement": np.asarray(displacement, np.float32),
        "keypoints": keypoints.astype(np.float32), "faces": rig.faces,
        "nail_tip_ids": rig.hand.nail_tip_ids,
    }
    return mesh, surface


_CACHE: dict[tuple, FineHand] = {}


def fine_hand_of(model: HandModel) -> FineHand:
    """`FineHand(model)`, cached per process by the model's side, name and template bytes."""
    key = (model.side, model.name, np.asarray(model.v_template).tobytes())
    if key not in _CACHE:
        _CACHE[key] = FineHand(model)
    return _CACHE[key]


def fine_hand(side: str = "right") -> FineHand:
    """The fine hand of the platform's synthetic hand (`synthetic_hand(side)`), cached per process."""
    from egopressure.hand.synthetic import synthetic_hand

    return fine_hand_of(synthetic_hand(side))


__all__ = [
    "BONE_SCALE", "CREASE_DEPTH_M", "CROSS_SECTION", "FineHand", "FineHandRig", "FineRest", "FineUVPressureSampler",
    "JOINT_OFFSET_M", "METACARPAL_SCALE", "NAIL_HEIGHT_M", "PALM_ARCH_M", "fine_hand", "fine_hand_assets",
    "fine_hand_of", "groundtruth_groups", "loop_subdivision", "red_green_refinement",
]
