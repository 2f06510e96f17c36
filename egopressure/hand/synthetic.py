"""The platform's own MANO-format hand, built procedurally (no MANO licence needed).

``synthetic_hand(side)`` returns a ``HandModel`` with exactly MANO's array
shapes: 778 vertices, 1538 triangles, 16 joints in MANO's tree and order, 10
shape directions, 135 pose correctives, a 45 x 45 PCA basis and a UV atlas.

Canonical frame (rest pose, metres; the same axes as MANO's own files)
----------------------------------------------------------------------
Right hand, flat, fingers together but slightly fanned, thumb abducted ~37 deg
in the palm plane:

- wrist joint (joint 0) at the origin; the open wrist boundary loop lies in
  the plane x = +0.006 m (z in [-0.027, 0.026], y in [-0.020, 0.015]);
- fingers point along **-x**: middle fingertip (tip vertex) at x = -0.1865 m,
  so the hand is 18.65 cm from the wrist joint; palm 8.6 cm broad across the
  knuckles (x ~ -0.085), 2.7 cm thick at mid-palm;
- **+y is dorsal** (back of the hand, nails; dorsal palm surface up to
  y ~ +0.014 m); the **palm faces -y**: palmar palm surface at y ~ -0.014 ..
  -0.020 m, finger pads at y ~ -0.006 .. -0.009 m. The rest thumb hangs
  palmar of the palm (its pad reaches y ~ -0.033 m), as in MANO's rest pose,
  so a flat palm-down hand touches with the thumb first unless the thumb is
  lifted (CMC extension, negative flexion);
- **+z is radial**: thumb at +z (tip vertex at z ~ +0.072 m), little finger
  at -z (palm edge at z ~ -0.047 m).

To lay the flat right hand palm-down on a surface whose outward normal is
``n``, rotate canonical -y onto -n (the palm) and -x onto the desired finger
direction. The left hand is the exact mirror: x -> -x (fingers along +x, thumb
still at +z, palm still facing -y), faces reversed, and a left-hand
axis-angle is the right-hand one with y and z negated
(``egopressure.hand.model.mirror_axis_angle``).

Construction
------------
The surface is two copies (dorsal and palmar) of one planar triangulated
"hand silhouette" domain D, glued along D's outline except at the wrist.
D is made of row strips: 10 palm rows (wrist to knuckles) and a web row, four
finger strips (5 columns each, 12 rows and a tip apex) on the web row, and a
thumb strip attached to the palm's radial edge. Interior points of D get a
dorsal and a palmar 3D position; outline points (the "rim": finger and palm
sides, web crotches, fingertip apices) are single vertices. The wrist side of
D is left open: 9 columns give a boundary loop of 2 x 8 = 16 edges, and with
V = 778 the Euler characteristic of a disk forces F = 2V - 18 = 1538.

Each 3D cross-section is a rounded (super-elliptic) profile: fingers are
octagons with a flatter dorsal side on the distal phalanx (nail), palmar pads
between the creases and knuckle bulges at the joints; the palm has knuckles on
the back, a hollow between the thenar and hypothenar eminences on the palm
side; fingertips are domes whose apex (the tip vertex) lies slightly palmar.

The UV atlas is the domain D itself, twice: the palmar copy on the left of the
unit square (about 70 % of the texture area, seen from outside: fingers up,
thumb right) and the dorsal copy on the right (mirrored, thumb left). The
seam is the outline (the rim), so every triangle maps without overlap.

Shape directions (``shapedirs[:, :, k]`` per unit beta, linearised around the
mean by central differences of the generator):

0. overall size: uniform scale about the wrist, +4 %;
1. finger length: phalanges of the four fingers, +5 %;
2. hand breadth: lateral (z) scale of the palm and finger spacing, finger
   widths following, +5 %;
3. palm thickness: dorsal-palmar (y) scale of the palm, +8 %;
4. finger girth: finger and thumb cross-sections, +7 %;
5. thumb length: thumb phalanges +6 % (the metacarpal +3 %);
6. palm length: wrist-to-knuckle distance (fingers and thumb move along), +5 %;
7. finger taper: distal narrowing of the fingers, +40 % of the taper;
8. little-finger length: the pinky's phalanges, +6 %;
9. pad fullness: palmar pads (finger pads, thenar, hypothenar, distal palm),
   +30 %.

Joints: ``J_regressor`` regresses each joint centre as a non-negative convex
combination of the vertices of the cross-sections around it (rows sum to 1),
so joints follow the shape blend shapes. Skinning weights are partitions of
unity along each digit (smooth ramps around every joint, 1.2 cm wide at the
MCPs, 1.8 / 1.4 cm at the PIPs / DIPs), blended laterally over the palm near
the knuckles; the thenar and the first web follow the thumb's CMC through a
harmonic field on the mesh graph (so the thin web's two sides move alike);
the result is Laplacian-smoothed, and the wrist loop stays rigid with the
wrist. Pose correctives (``posedirs``) act in each joint's skinning blend:
a dorsal knuckle bulge and a palmar crease (the flexor side's tissue pushed
in rather than interpenetrating) that grow with flexion, and a lateral bulge
(volume preservation) growing with 1 - cos of the bend angle.
``hands_components`` / ``hands_mean`` are the PCA of the anatomical pose prior
(``egopressure.hand.prior``: joint limits, couplings and a grasp / press pose
set written independently of the simulator's pose library
``egopressure.hand.poses``, so simulated motion does not lie inside the
fitter's subspace by construction); 25 components capture 99.2 % of the
prior samples' energy.

The rest mesh, every shape direction at +-2 and every named pose are free of
self-intersection (tests check it); volume ~260 ml with the wrist capped.

Modules: the generator's geometry (shape parameters, skeleton,
cross-sections) is `egopressure.hand.synthetic_geometry`, the rig (skinning
weights, joint regressor, pose correctives) `egopressure.hand.synthetic_rig`;
this module numbers the slots into the mesh (topology, UV atlas) and
assembles the `HandModel` (shape directions, articulation PCA).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from egopressure.hand import anatomy
from egopressure.hand.model import NUM_FACES, NUM_VERTICES, HandModel
from egopressure.hand.synthetic_geometry import (DIGIT_ROWS, FINGERS_ULNAR_TO_RADIAL, PALM_ROW_N, PALM_ROW_S,
                                                 THUMB_BASE_ROWS, WEB_ROW, HandGeometry, ShapeParams, Slot)
from egopressure.hand.synthetic_rig import joint_regressor, pose_correctives, skinning_weights

SHAPE_DIRECTIONS: tuple[tuple[str, float, str], ...] = (
    ("scale", 0.04, "overall size: uniform scale about the wrist"),
    ("finger_length", 0.05, "length of the four fingers' phalanges"),
    ("palm_width", 0.05, "hand breadth: lateral scale of palm, finger spacing and widths"),
    ("palm_thickness", 0.08, "dorsal-palmar thickness of the palm"),
    ("finger_thickness", 0.07, "girth of fingers and thumb"),
    ("thumb_length", 0.06, "length of the thumb phalanges (the metacarpal at half the rate)"),
    ("palm_length", 0.05, "wrist-to-knuckle length of the palm"),
    ("finger_taper", 0.40, "distal narrowing of the fingers"),
    ("pinky_length", 0.06, "length of the little finger"),
    ("pad_fullness", 0.30, "fullness of the palmar pads and eminences"),
)
"""(ShapeParams field, change per unit beta, description) for betas 0..9."""


# ----------------------------------------------------------------------------
# Topology: the domain D, its triangles, and the 3D vertex numbering


def _zipper(row_a, tau_a, row_b, tau_b):
    """Triangulate the strip between two rows (lists of D ids ordered by tau).

    Returns triangles counter-clockwise when tau grows to the right and row b
    lies above row a.
    """
    tris = []
    i = j = 0
    m, n = len(row_a) - 1, len(row_b) - 1
    while i < m or j < n:
        adv_a = j == n or (i < m and tau_a[i + 1] <= tau_b[j + 1])
        if adv_a:
            tris.append((row_a[i], row_a[i + 1], row_b[j]))
            i += 1
        else:
            tris.append((row_a[i], row_b[j + 1], row_b[j]))
            j += 1
    return tris


@dataclass(frozen=True)
class _Topology:
    keys: tuple  # D slot keys, in D order
    d_faces: np.ndarray  # (F_D, 3) D ids, counter-clockwise in the layout
    top_index: np.ndarray  # (N_D,) 3D vertex of the dorsal copy
    bottom_index: np.ndarray  # (N_D,) 3D vertex of the palmar copy
    faces: np.ndarray  # (1538, 3)
    face_is_dorsal: np.ndarray  # (1538,) bool
    num_vertices: int


def _build_topology(geo: HandGeometry) -> _Topology:
    slots = geo.slots
    order: list[tuple] = []
    for i in range(len(PALM_ROW_S) + 1):
        n = 17 if i == WEB_ROW else PALM_ROW_N[i]
        order += [("palm", i, j) for j in range(n)]
    for name in anatomy.DIGITS:
        owner = name
        order += [(owner, r, c) for r in range(1, DIGIT_ROWS + 1) for c in range(5)]
        order.append((owner, "apex"))
    dindex = {k: i for i, k in enumerate(order)}
    assert set(order) == set(slots), "every slot must be numbered exactly once"

    faces_d = []
    palm_rows = [[dindex[("palm", i, j)] for j in range(17 if i == WEB_ROW else PALM_ROW_N[i])]
                 for i in range(WEB_ROW + 1)]
    for i in range(WEB_ROW):
        faces_d += _zipper(palm_rows[i], geo.row_tau[i], palm_rows[i + 1], geo.row_tau[i + 1])
    tau5 = np.linspace(-1, 1, 5)
    for k, name in enumerate(FINGERS_ULNAR_TO_RADIAL):
        rows = [palm_rows[WEB_ROW][4 * k: 4 * k + 5]]
        rows += [[dindex[(name, r, c)] for c in range(5)] for r in range(1, DIGIT_ROWS + 1)]
        for a, b in zip(rows[:-1], rows[1:]):
            faces_d += _zipper(a, tau5, b, tau5)
        apex = dindex[(name, "apex")]
        faces_d += [(rows[-1][c], rows[-1][c + 1], apex) for c in range(4)]
    lo, hi = THUMB_BASE_ROWS
    base = [palm_rows[i][-1] for i in range(hi, lo - 1, -1)]
    rows = [base] + [[dindex[("thumb", r, c)] for c in range(5)] for r in range(1, DIGIT_ROWS + 1)]
    faces_d += _zipper(rows[0], np.linspace(-1, 1, len(base)), rows[1], tau5)
    for a, b in zip(rows[1:-1], rows[2:]):
        faces_d += _zipper(a, tau5, b, tau5)
    apex = dindex[("thumb", "apex")]
    faces_d += [(rows[-1][c], rows[-1][c + 1], apex) for c in range(4)]
    d_faces = np.array(faces_d, dtype=np.int64)

    top_index = np.zeros(len(order), dtype=np.int64)
    bottom_index = np.zeros(len(order), dtype=np.int64)
    nv = 0
    for i, key in enumerate(order):
        top_index[i] = nv
        nv += 1
        if slots[key].shared:
            bottom_index[i] = top_index[i]
        else:
            bottom_index[i] = nv
            nv += 1
    # Palmar copy keeps D's orientation (CCW in the (z, s) layout = normal -y);
    # the dorsal copy is reversed. Faces that collapse (rim-only) are dropped.
    top_faces = top_index[d_faces][:, ::-1]
    bot_faces = bottom_index[d_faces]
    faces = np.concatenate([top_faces, bot_faces])
    is_dorsal = np.concatenate([np.ones(len(d_faces), bool), np.zeros(len(d_faces), bool)])
    return _Topology(tuple(order), d_faces, top_index, bottom_index, faces, is_dorsal, nv)


def _positions(geo: HandGeometry, topo: _Topology) -> np.ndarray:
    v = np.zeros((topo.num_vertices, 3))
    for i, key in enumerate(topo.keys):
        sl = geo.slots[key]
        v[topo.top_index[i]] = sl.top
        v[topo.bottom_index[i]] = sl.bottom
    return v



def _vertex_slots(topo: _Topology, geo: HandGeometry) -> list[Slot]:
    """The slot of every 3D vertex (V,)."""
    out: list = [None] * topo.num_vertices
    for i, key in enumerate(topo.keys):
        out[topo.top_index[i]] = geo.slots[key]
        out[topo.bottom_index[i]] = geo.slots[key]
    return out


# ----------------------------------------------------------------------------
# UV atlas

UV_PALMAR_SHARE = 0.70
"""Target fraction of the UV square's used area given to the palmar chart."""


def _uv_atlas(geo: HandGeometry, topo: _Topology) -> tuple[np.ndarray, np.ndarray]:
    """UV coordinates (2 N_D, 2) and UV faces (1538, 3): palmar chart left, dorsal chart right."""
    lay = np.array([geo.slots[k].layout for k in topo.keys])  # (N_D, 2): (z, s)
    lo, hi = lay.min(axis=0), lay.max(axis=0)
    ext = hi - lo
    margin, gap = 0.01, 0.02
    ratio = np.sqrt((1 - UV_PALMAR_SHARE) / UV_PALMAR_SHARE)  # dorsal / palmar scale
    sp = min((1 - 2 * margin - gap) / (ext[0] * (1 + ratio)), (1 - 2 * margin) / ext[1])
    sd = ratio * sp
    palmar = np.stack([margin + (lay[:, 0] - lo[0]) * sp, margin + (lay[:, 1] - lo[1]) * sp], axis=1)
    u0 = margin + ext[0] * sp + gap
    dorsal = np.stack([u0 + (hi[0] - lay[:, 0]) * sd, 1 - margin - (hi[1] - lay[:, 1]) * sd], axis=1)
    uv = np.concatenate([palmar, dorsal])
    nd = len(topo.keys)
    d = topo.d_faces
    uv_faces = np.concatenate([(d + nd)[:, ::-1], d])  # same order as topo.faces
    return uv, uv_faces


# ----------------------------------------------------------------------------
# Assembly


def _geometry_vertices(p: ShapeParams, topo: _Topology) -> np.ndarray:
    return _positions(HandGeometry(p), topo)


def _shape_dirs(topo: _Topology, h: float = 0.25) -> np.ndarray:
    """(V, 3, 10) per unit beta: central differences of the generator over SHAPE_DIRECTIONS."""
    base = ShapeParams()
    out = np.zeros((topo.num_vertices, 3, len(SHAPE_DIRECTIONS)))
    for k, (field_name, step, _) in enumerate(SHAPE_DIRECTIONS):
        val = getattr(base, field_name)
        plus = _geometry_vertices(dataclasses.replace(base, **{field_name: val + h * step}), topo)
        minus = _geometry_vertices(dataclasses.replace(base, **{field_name: val - h * step}), topo)
        out[:, :, k] = (plus - minus) / (2 * h)
    return out


def articulation_pca() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The synthetic hand's articulation PCA (right hand).

    Returns ``components`` (45, 45), ``mean`` (45,) rad, ``explained`` (45,)
    (cumulative energy fraction, see ``pca.fit_articulation_pca``) and the
    samples' coefficients (N, 45) (MANO's ``hands_coeffs``): the PCA of the
    anatomical prior, ``egopressure.hand.prior.anatomical_pca`` (N =
    ``prior.PRIOR_SAMPLES`` samples, seed ``prior.PRIOR_SEED``). It never
    uses the simulator's pose sampler (``egopressure.hand.poses``).
    """
    return _articulation_pca()


def _articulation_pca():
    """``prior.anatomical_pca()`` (cached there, read-only arrays)."""
    from egopressure.hand.prior import anatomical_pca

    return anatomical_pca()


@functools.lru_cache(maxsize=2)
def synthetic_hand(side: str = "right") -> HandModel:
    """The procedural MANO-format hand for ``side`` ("right" or "left"); see the module docstring.

    Deterministic and cached (the returned model's arrays are read-only).
    """
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    if side == "left":
        return synthetic_hand("right").mirrored().replace(name="synthetic-left")
    geo = HandGeometry(ShapeParams())
    topo = _build_topology(geo)
    if topo.num_vertices != NUM_VERTICES or len(topo.faces) != NUM_FACES:
        raise AssertionError(f"synthetic hand has {topo.num_vertices} vertices / {len(topo.faces)} faces")
    verts = _positions(geo, topo)
    slots = _vertex_slots(topo, geo)
    weights = skinning_weights(verts, slots, geo.sk, topo.faces)
    j_reg = joint_regressor(verts, slots, geo.sk.joints())
    posedirs = pose_correctives(verts, topo.faces, weights, anatomy.PARENTS)
    shapedirs = _shape_dirs(topo)
    uv, uv_faces = _uv_atlas(geo, topo)
    comps, mean, _, _ = _articulation_pca()
    tips = []
    for name in anatomy.TIP_ORDER:
        i = topo.keys.index((name, "apex"))
        tips.append(topo.top_index[i])
    return HandModel(
        side="right", v_template=verts, shapedirs=shapedirs, posedirs=posedirs, J_regressor=j_reg,
        weights=weights, parents=anatomy.PARENTS, faces=topo.faces, hands_components=comps,
        hands_mean=mean, tip_vertex_ids=np.array(tips), uv_coords=uv, uv_faces=uv_faces,
        name="synthetic-right",
    )
