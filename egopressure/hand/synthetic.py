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
``hands_components`` / ``hands_mean`` are a PCA of articulations sampled from
the pose library (``egopressure.hand.poses``); 25 components capture 99.2 %
of the sampled articulations' energy.

The rest mesh, every shape direction at +-2 and every named pose are free of
self-intersection (tests check it); volume ~260 ml with the wrist capped.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls
from scipy.spatial.transform import Rotation, Slerp

from egopressure.hand import anatomy
from egopressure.hand.model import NUM_FACES, NUM_VERTICES, HandModel

# ----------------------------------------------------------------------------
# Shape parameters of the generator


@dataclass(frozen=True)
class ShapeParams:
    """Relative shape factors of the generator; all 1.0 is the mean hand."""

    scale: float = 1.0
    finger_length: float = 1.0
    palm_width: float = 1.0
    palm_thickness: float = 1.0
    finger_thickness: float = 1.0
    thumb_length: float = 1.0
    palm_length: float = 1.0
    finger_taper: float = 1.0
    pinky_length: float = 1.0
    pad_fullness: float = 1.0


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

FINGERS_ULNAR_TO_RADIAL = ("pinky", "ring", "middle", "index")

# Palm rows: distance s along the hand (m) and number of columns (incl. rims).
_PALM_ROW_S = np.array([-0.006, 0.002, 0.0122, 0.0224, 0.0326, 0.0428, 0.0530, 0.0650, 0.0765, 0.0870])
_PALM_ROW_N = (9, 11, 13, 13, 13, 15, 15, 17, 17, 17)
_THUMB_ROWS = (1, 6)  # palm rows whose radial rims bound the thumb's base
_FINGER_ROWS = 12
_THUMB_LOFT = (0.25, 0.5, 0.75)  # thumb rows 1..3 between the base and the MCP ring
_WEB_ROW = len(_PALM_ROW_S)  # row 10: the web row, built from the finger bases
_FINGER_ALIGN = {7: 0.4, 8: 0.75, 9: 1.0}  # palm rows whose columns follow the fingers

# Palm outline and thickness tables over s (mean shape).
_PALM_KNOTS = np.array([-0.006, 0.004, 0.020, 0.040, 0.060, 0.075, 0.087, 0.100])
_PALM_ZU = np.array([-0.0265, -0.0300, -0.0360, -0.0405, -0.0435, -0.0450, -0.0445, -0.0410])
_PALM_ZR = np.array([0.0255, 0.0280, 0.0315, 0.0345, 0.0380, 0.0405, 0.0412, 0.0380])
_PALM_YC = np.array([-0.0010, -0.0015, -0.0020, -0.0020, -0.0015, -0.0008, 0.0, 0.0])
_PALM_HD = np.array([0.0160, 0.0156, 0.0146, 0.0135, 0.0124, 0.0113, 0.0108, 0.0097])
_PALM_HP = np.array([0.0185, 0.0187, 0.0176, 0.0165, 0.0152, 0.0138, 0.0128, 0.0110])

_NAIL_FLATTEN = 0.10  # the nail plate lowers the dorsal crest by 10 % ...
_NAIL_SHOULDER = 0.22  # ... and raises its shoulders by 22 %: a flat plate, not a round top
_FINGER_W0 = {"index": 0.0093, "middle": 0.0096, "ring": 0.0089, "pinky": 0.0079}
_FINGER_WEB_U = {"index": 0.016, "middle": 0.016, "ring": 0.015, "pinky": 0.012}

# Thumb base ring (on the palm's radial side) and thumb cross-sections.
_THUMB_BASE_HD = 0.0110
_THUMB_BASE_HP = 0.0150
_THUMB_BASE_BULGE = 0.0030
_THUMB_W = (0.0105, 0.0098, 0.0088)  # half-width at MCP, IP, tip
_THUMB_HD = 0.78
_THUMB_HP = 0.88


def _interp(s, table, params_s=1.0):
    return np.interp(np.asarray(s) / params_s, _PALM_KNOTS, table)


def _gauss(x, sigma):
    return np.exp(-((np.asarray(x) / sigma) ** 2))


def _smoothstep(x):
    """Smooth ramp: 0 for x <= -1, 1 for x >= 1, C1 in between."""
    t = np.clip((np.asarray(x) + 1.0) * 0.5, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _superellipse(t, p):
    return np.clip(1.0 - np.abs(t) ** p, 0.0, 1.0) ** (1.0 / p)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------
# Geometry: 3D positions (dorsal copy, palmar copy) and 2D layout of every slot


@dataclass
class _Slot:
    key: tuple
    top: np.ndarray  # (3,) dorsal copy
    bottom: np.ndarray  # (3,) palmar copy (== top for rim slots)
    layout: np.ndarray  # (2,) position in the planar domain D: (z, s)
    shared: bool  # on D's outline: one 3D vertex
    piece: str  # "palm", a finger name or "thumb"
    u: float = 0.0  # axial coordinate along the digit from its first joint (m)


class _Skeleton:
    """Rest skeleton for a set of shape parameters (before the global scale)."""

    def __init__(self, p: ShapeParams):
        self.p = p
        self.finger = {}
        for name in FINGERS_ULNAR_TO_RADIAL:
            mcp = anatomy.FINGER_MCP[name].copy()
            mcp[0] *= p.palm_length
            mcp[2] *= p.palm_width
            lengths = np.array(anatomy.FINGER_LENGTHS[name]) * p.finger_length
            if name == "pinky":
                lengths = lengths * p.pinky_length
            self.finger[name] = (mcp, anatomy.finger_direction(name), lengths)
        pts = np.stack(anatomy.THUMB_POINTS).copy()
        cmc = pts[0].copy()
        cmc[0] *= p.palm_length
        cmc[2] *= p.palm_width
        seg = np.diff(pts, axis=0)  # metacarpal, proximal, distal
        seg[0, 0] *= 1.0 + 0.5 * (p.palm_length - 1.0)
        # Thumb length acts on the phalanges and, at half the rate, the metacarpal
        # (the metacarpal is buried in the thenar; keeps the web well formed).
        seg *= np.array([1.0 + 0.5 * (p.thumb_length - 1.0), p.thumb_length, p.thumb_length])[:, None]
        self.thumb = cmc + np.concatenate([np.zeros((1, 3)), np.cumsum(seg, axis=0)])  # (4, 3) CMC, MCP, IP, tip

    def joints(self) -> np.ndarray:
        j = np.zeros((16, 3))
        for name in FINGERS_ULNAR_TO_RADIAL:
            mcp, d, (lp, lm, _) = self.finger[name]
            ids = anatomy.DIGIT_JOINTS[name]
            j[ids[0]], j[ids[1]], j[ids[2]] = mcp, mcp + lp * d, mcp + (lp + lm) * d
        j[13:16] = self.thumb[:3]
        return j


def _finger_profile(name, u, sk: _Skeleton):
    """Half-width, dorsal height, palmar depth (m) and dorsal shoulder factor along a finger."""
    p = sk.p
    _, _, (lp, lm, ld) = sk.finger[name]
    big = lp + lm + ld
    w0 = _FINGER_W0[name] * p.finger_thickness * p.palm_width
    taper = 0.20 * p.finger_taper
    w = w0 * (1.0 - taper * u / big) * (1.0 + 0.05 * _gauss(u - lp, 0.004) + 0.04 * _gauss(u - lp - lm, 0.0035))
    hd = 0.83 * w + p.finger_thickness * (0.0007 * _gauss(u - lp, 0.003) + 0.0005 * _gauss(u - lp - lm, 0.003))
    pads = (0.0012 * _gauss(u - 0.5 * (lp + _FINGER_WEB_U[name]), 0.008)
            + 0.0009 * _gauss(u - (lp + 0.5 * lm), 0.006)
            + 0.0016 * _gauss(u - (big - 0.008), 0.005))
    creases = 0.0006 * _gauss(u - lp, 0.002) + 0.0005 * _gauss(u - lp - lm, 0.002)
    hp = 0.90 * w + p.pad_fullness * pads - creases
    # Nail plate on the distal phalanx: a flatter, boxier dorsal side.
    plate = _smoothstep((u - (lp + lm + 0.004)) / 0.003)
    hd = hd * (1.0 - _NAIL_FLATTEN * plate)
    return w, hd, hp, 1.0 + _NAIL_SHOULDER * plate


def _ring(center, lat, dor, w, hd, hp, k_top=1.0, k_bot=1.04):
    """Octagonal cross-section: (5, 3) dorsal and (5, 3) palmar points, columns c0..c4.

    Column c sits at angle pi * (1 - c / 4) from +lat: c0 at -lat, c2 on top /
    bottom, c4 at +lat; c0 and c4 are rim points (top == bottom).
    """
    theta = np.pi * (1.0 - np.arange(5) / 4.0)
    cs, sn = np.cos(theta), np.sin(theta)
    shoulder = np.where(np.isin(np.arange(5), (1, 3)), 1.0, 0.0)
    kt = 1.0 + (k_top - 1.0) * shoulder
    kb = 1.0 + (k_bot - 1.0) * shoulder
    sn = np.where(np.abs(sn) < 1e-12, 0.0, sn)
    base = center[None] + (w * cs)[:, None] * lat[None]
    top = base + (hd * sn * kt)[:, None] * dor[None]
    bot = base - (hp * sn * kb)[:, None] * dor[None]
    return top, bot


def _frame_slerp(fa, fb, t):
    """Interpolate two frames (rows a, lat, dor) by rotation slerp."""
    rots = Rotation.from_matrix(np.stack([fa.T, fb.T]))
    return Slerp([0.0, 1.0], rots)([t]).as_matrix()[0].T


class _Geometry:
    """All slots of the hand for one set of shape parameters."""

    def __init__(self, p: ShapeParams):
        self.p = p
        self.sk = _Skeleton(p)
        self.slots: dict[tuple, _Slot] = {}
        self._fingers()
        self._palm()
        self._thumb()
        if p.scale != 1.0:
            for sl in self.slots.values():
                sl.top = sl.top * p.scale
                sl.bottom = sl.bottom * p.scale

    # -- helpers -------------------------------------------------------
    def _palm_tables(self, s):
        p = self.p
        zu = _interp(s, _PALM_ZU, p.palm_length) * p.palm_width
        zr = _interp(s, _PALM_ZR, p.palm_length) * p.palm_width
        yc = _interp(s, _PALM_YC, p.palm_length) * p.palm_thickness
        hd = _interp(s, _PALM_HD, p.palm_length) * p.palm_thickness
        hp = _interp(s, _PALM_HP, p.palm_length) * p.palm_thickness
        return zu, zr, yc, hd, hp

    def _add(self, key, top, bottom, layout, shared, piece, u=0.0):
        self.slots[key] = _Slot(key, np.asarray(top, float), np.asarray(bottom, float),
                                np.asarray(layout, float), shared, piece, float(u))

    # -- fingers -------------------------------------------------------
    def finger_rows_u(self, name):
        _, _, (lp, lm, ld) = self.sk.finger[name]
        big = lp + lm + ld
        uw = _FINGER_WEB_U[name]
        rho = self._tip_radius(name)
        uc = big - rho
        a = lp - 0.004
        rows = [uw + (a - uw) / 3.0, uw + 2.0 * (a - uw) / 3.0, a, lp, lp + 0.004, lp + 0.5 * lm,
                lp + lm - 0.0035, lp + lm, lp + lm + 0.0035, uc]
        dome = [np.deg2rad(60.0), np.deg2rad(30.0)]
        return np.array(rows), uc, rho, dome

    def _tip_radius(self, name):
        _, _, (lp, lm, ld) = self.sk.finger[name]
        w, _, _, _ = _finger_profile(name, lp + lm + ld, self.sk)
        return 0.95 * float(w)

    def _fingers(self):
        sk = self.sk
        self.web_ring = {}
        for name in FINGERS_ULNAR_TO_RADIAL:
            mcp, d, (lp, lm, ld) = sk.finger[name]
            lat = np.cross([0.0, 1.0, 0.0], d)
            dor = np.array([0.0, 1.0, 0.0])
            rows, uc, rho, dome = self.finger_rows_u(name)
            lat2 = np.array([lat[2], -lat[0]])  # layout direction of +lat in (z, s)

            def ring_at(u, scale=1.0, center_shift=0.0, name=name, mcp=mcp, d=d, lat=lat, dor=dor):
                w, hd, hp, nail = _finger_profile(name, u, sk)
                c = mcp + u * d - center_shift * dor
                top, bot = _ring(c, lat, dor, w * scale, hd * scale, hp * scale, k_top=nail)
                lay = np.array([c[2], -c[0]])[None] + (np.linspace(-1, 1, 5) * w * scale)[:, None] * lat2
                return top, bot, lay

            self.web_ring[name] = ring_at(_FINGER_WEB_U[name]) + (_FINGER_WEB_U[name],)
            all_u = list(rows) + [uc + rho * np.cos(phi) for phi in dome]
            for r, u in enumerate(all_u, start=1):
                if r <= len(rows):
                    top, bot, lay = ring_at(u)
                else:
                    phi = dome[r - len(rows) - 1]
                    top, bot, lay = ring_at(u, scale=np.sin(phi), center_shift=0.25 * rho * (1 - np.sin(phi)))
                for c in range(5):
                    shared = c in (0, 4)
                    t = top[c] if not shared else 0.5 * (top[c] + bot[c])
                    b = bot[c] if not shared else t
                    self._add((name, r, c), t, b, lay[c], shared, name, u)
            tip = mcp + (lp + lm + ld) * d - 0.25 * rho * dor
            self._add((name, "apex"), tip, tip, [tip[2], -tip[0]], True, name, lp + lm + ld)

    # -- palm ----------------------------------------------------------
    def _palm(self):
        p, sk = self.p, self.sk
        # Web row (row 10) from the finger base rings, ulnar -> radial.
        web_cols = []  # (top, bottom, layout, shared)
        names = FINGERS_ULNAR_TO_RADIAL
        for k, name in enumerate(names):
            top, bot, lay, _ = self.web_ring[name]
            if k == 0:
                web_cols.append((top[0], bot[0], lay[0], True))
            for c in (1, 2, 3):
                web_cols.append((top[c], bot[c], lay[c], False))
            if k + 1 < len(names):
                ntop, nbot, nlay, _ = self.web_ring[names[k + 1]]
                w3 = 0.5 * (top[4] + ntop[0]) - np.array([0.0, 0.002, 0.0])
                web_cols.append((w3, w3, 0.5 * (lay[4] + nlay[0]), True))
            else:
                web_cols.append((top[4], bot[4], lay[4], True))
        assert len(web_cols) == 17
        zweb = np.array([c[2][0] for c in web_cols])
        t_web = 2.0 * (zweb - zweb[0]) / (zweb[-1] - zweb[0]) - 1.0
        self.row_tau = {}
        for j, (t, b, lay, shared) in enumerate(web_cols):
            sv = 0.5 * (t + b) if shared else None
            self._add(("palm", _WEB_ROW, j), sv if shared else t, sv if shared else b, lay, shared, "palm")
        self.row_tau[_WEB_ROW] = t_web

        mcp_s = {n: -sk.finger[n][0][0] for n in names}
        mcp_z = {n: sk.finger[n][0][2] for n in names}
        lo, hi = _THUMB_ROWS
        s_web = np.array([-c[0][0] for c in web_cols])  # the web row follows the fingers' MCP arc
        for i, (s0, n) in enumerate(zip(_PALM_ROW_S, _PALM_ROW_N)):
            s = np.full(n, s0 * p.palm_length)
            if i in _FINGER_ALIGN:
                # Knuckle rows curve with the MCP arc too (the little finger's sits lower).
                s = s + 0.9 * _FINGER_ALIGN[i] * (s_web - s_web.max())
            zu, zr, yc, hd, hp = self._palm_tables(s)
            tau = np.linspace(-1.0, 1.0, n)
            opened = lo < i < hi
            t = np.sin(tau * np.pi / 2.0)
            if opened:
                t = np.where(tau > 0, tau, t)
            if i in _FINGER_ALIGN:
                t_al = np.interp(np.linspace(0, 1, n), np.linspace(0, 1, 17), t_web)
                t = (1 - _FINGER_ALIGN[i]) * t + _FINGER_ALIGN[i] * t_al
            zc, hw = 0.5 * (zr + zu), 0.5 * (zr - zu)
            z = zc + hw * t
            gd = _superellipse(t, 2.3)
            gp = _superellipse(t, 2.8)
            # Dorsal knuckles; palmar eminences, distal pads and the hollow.
            knuck = sum(0.0022 * _gauss(s - mcp_s[nm], 0.007) * _gauss(z - mcp_z[nm], 0.006) for nm in names)
            sp = s / p.palm_length
            pads = p.pad_fullness * (
                0.0030 * _gauss(sp - 0.025, 0.018) * _gauss(t - 0.75, 0.35)
                + 0.0030 * _gauss(sp - 0.040, 0.025) * _gauss(t + 0.70, 0.35)
                + 0.0015 * _gauss(sp - 0.082, 0.008)
            ) - 0.0020 * _gauss(sp - 0.055, 0.020) * _gauss(t, 0.5)
            top_h = hd * gd + knuck * p.palm_thickness
            bot_h = (hp + pads * p.palm_thickness) * gp
            if opened:
                xi = self._thumb_xi(i)
                ring_top = _THUMB_BASE_HD * p.palm_thickness * np.sqrt(max(0.0, 1 - xi * xi))
                ring_bot = _THUMB_BASE_HP * p.palm_thickness * np.sqrt(max(0.0, 1 - xi * xi))
                wgt = np.where(tau > 0, _smoothstep(2.0 * tau - 1.0), 0.0)
                top_h = (1 - wgt) * top_h + wgt * ring_top
                bot_h = (1 - wgt) * bot_h + wgt * ring_bot
                z = z + wgt * _THUMB_BASE_BULGE * np.sqrt(max(0.0, 1 - xi * xi))
            x = -s
            for j in range(n):
                shared = j == 0 or (j == n - 1 and not opened)
                top = np.array([x[j], yc[j] + top_h[j], z[j]])
                bot = np.array([x[j], yc[j] - bot_h[j], z[j]])
                if shared:
                    top = bot = np.array([x[j], yc[j], z[j]])
                lay = np.array([zc[j] + hw[j] * tau[j], s[j]])
                self._add(("palm", i, j), top, bot, lay, shared, "palm")
            self.row_tau[i] = tau

    def _thumb_xi(self, i):
        """Position of palm row i along the thumb base: -1 at the proximal end, +1 at the web."""
        lo, hi = _THUMB_ROWS
        return -1.0 + 2.0 * (i - lo) / (hi - lo)

    # -- thumb ---------------------------------------------------------
    def _thumb(self):
        p, sk = self.p, self.sk
        cmc, mcp, ip, tip = sk.thumb
        frames = anatomy.joint_frames()
        f13, f14, f15 = frames[13], frames[14], frames[15]
        lo, hi = _THUMB_ROWS
        # Base ring, resampled at the 5 thumb columns (c0 at the web, c4 proximal).
        base = [self.slots[("palm", i, _PALM_ROW_N[i] - 1)] for i in range(hi, lo - 1, -1)]
        s_lo, s_hi = -base[-1].top[0], -base[0].top[0]
        theta = np.pi * (1.0 - np.arange(5) / 4.0)
        xi = -np.cos(theta)  # +1 at c0 (web) .. -1 at c4
        s_b = 0.5 * (s_lo + s_hi) + 0.5 * (s_hi - s_lo) * xi
        zu, zr, yc, hd, hp = self._palm_tables(s_b)
        hgt = np.sqrt(np.clip(1 - xi ** 2, 0, None))
        z_b = zr + _THUMB_BASE_BULGE * hgt
        base_top = np.stack([-s_b, yc + _THUMB_BASE_HD * p.palm_thickness * hgt, z_b], axis=1)
        base_bot = np.stack([-s_b, yc - _THUMB_BASE_HP * p.palm_thickness * hgt, z_b], axis=1)
        base_top[0] = base_bot[0] = base[0].top
        base_top[4] = base_bot[4] = base[-1].top
        base_lay = np.stack([zr, s_b], axis=1)
        base_lay[0], base_lay[4] = base[0].layout, base[-1].layout

        ft = p.finger_thickness
        l14 = np.linalg.norm(ip - mcp)
        l15 = np.linalg.norm(tip - ip)
        a14, a15 = _unit(ip - mcp), _unit(tip - ip)
        rho = 0.92 * _THUMB_W[2] * ft

        def ring(center, fr, w, hd_, hp_, k_top=1.0):
            a, lat, dor = fr
            top, bot = _ring(center, lat, dor, w, hd_, hp_, k_top=k_top, k_bot=1.06)
            lat2 = _unit(np.array([lat[2], -lat[0]]))
            lay = np.array([center[2], -center[0]])[None] + (np.linspace(-1, 1, 5) * w)[:, None] * lat2
            return top, bot, lay

        def dims(u):
            """Half-width, dorsal, palmar (m) at distance u from the MCP along the thumb."""
            w = np.interp(u, [0.0, l14, l14 + l15], _THUMB_W) * ft
            w = w * (1.0 + 0.04 * _gauss(u - l14, 0.004))
            pads = p.pad_fullness * (0.0012 * _gauss(u - 0.5 * l14, 0.007) + 0.0014 * _gauss(u - (l14 + l15 - 0.009), 0.005))
            hd_ = _THUMB_HD * w + 0.0006 * ft * _gauss(u - l14, 0.003)
            hp_ = _THUMB_HP * w + pads - 0.0005 * _gauss(u - l14, 0.002)
            plate = _smoothstep((u - (l14 + 0.004)) / 0.003)
            return w, hd_ * (1.0 - _NAIL_FLATTEN * plate), hp_, 1.0 + _NAIL_SHOULDER * plate

        rows = []  # (top, bottom, layout, u)
        f_mcp = _frame_slerp(f13, f14, 0.5)
        w, hd_, hp_, nail = dims(0.0)
        mcp_ring = ring(mcp, f_mcp, w, hd_, hp_)
        cen_b = 0.5 * (base_top + base_bot)
        for f in _THUMB_LOFT:
            # Ruled loft from the base ring to the MCP ring, inflated (thenar).
            top = (1 - f) * base_top + f * mcp_ring[0]
            bot = (1 - f) * base_bot + f * mcp_ring[1]
            cen = ((1 - f) * cen_b + f * 0.5 * (mcp_ring[0] + mcp_ring[1])).mean(axis=0)
            # Rims (c0: the web's free margin, c4) are not inflated.
            infl = 0.18 * np.sin(np.pi * f) * np.array([0.0, 0.6, 1.0, 1.0, 0.6])[:, None]
            top = top + 0.6 * infl * (top - cen)
            bot = bot + infl * (bot - cen)
            lay = (1 - f) * base_lay + f * mcp_ring[2]
            rows.append((top, bot, lay, -(1 - f) * np.linalg.norm(mcp - cmc)))
        rows.append(mcp_ring + (0.0,))
        for u, fr in ((0.005, f14), (0.5 * l14, f14), (l14 - 0.004, f14)):
            w, hd_, hp_, nail = dims(u)
            rows.append(ring(mcp + u * a14, fr, w, hd_, hp_, nail) + (u,))
        f_ip = _frame_slerp(f14, f15, 0.5)
        for u, fr in ((l14, f_ip), (l14 + 0.004, f15), (l14 + l15 - rho, f15)):
            w, hd_, hp_, nail = dims(u)
            rows.append(ring(ip + (u - l14) * a15, fr, w, hd_, hp_, nail) + (u,))
        uc = l14 + l15 - rho
        for phi in (np.deg2rad(60.0), np.deg2rad(30.0)):
            u = uc + rho * np.cos(phi)
            w, hd_, hp_, nail = dims(u)
            sc = np.sin(phi)
            c = ip + (u - l14) * a15 - 0.25 * rho * (1 - sc) * f15[2]
            rows.append(ring(c, f15, w * sc, hd_ * sc, hp_ * sc, nail) + (u,))
        assert len(rows) == _FINGER_ROWS
        for r, (top, bot, lay, u) in enumerate(rows, start=1):
            for c in range(5):
                shared = c in (0, 4)
                t = 0.5 * (top[c] + bot[c]) if shared else top[c]
                b = t if shared else bot[c]
                self._add(("thumb", r, c), t, b, lay[c], shared, "thumb", u)
        apex = tip - 0.25 * rho * f15[2]
        self._add(("thumb", "apex"), apex, apex, [apex[2], -apex[0]], True, "thumb", l14 + l15)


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


def _build_topology(geo: _Geometry) -> _Topology:
    slots = geo.slots
    order: list[tuple] = []
    for i in range(len(_PALM_ROW_S) + 1):
        n = 17 if i == _WEB_ROW else _PALM_ROW_N[i]
        order += [("palm", i, j) for j in range(n)]
    for name in anatomy.DIGITS:
        owner = name
        order += [(owner, r, c) for r in range(1, _FINGER_ROWS + 1) for c in range(5)]
        order.append((owner, "apex"))
    dindex = {k: i for i, k in enumerate(order)}
    assert set(order) == set(slots), "every slot must be numbered exactly once"

    faces_d = []
    palm_rows = [[dindex[("palm", i, j)] for j in range(17 if i == _WEB_ROW else _PALM_ROW_N[i])]
                 for i in range(_WEB_ROW + 1)]
    for i in range(_WEB_ROW):
        faces_d += _zipper(palm_rows[i], geo.row_tau[i], palm_rows[i + 1], geo.row_tau[i + 1])
    tau5 = np.linspace(-1, 1, 5)
    for k, name in enumerate(FINGERS_ULNAR_TO_RADIAL):
        rows = [palm_rows[_WEB_ROW][4 * k: 4 * k + 5]]
        rows += [[dindex[(name, r, c)] for c in range(5)] for r in range(1, _FINGER_ROWS + 1)]
        for a, b in zip(rows[:-1], rows[1:]):
            faces_d += _zipper(a, tau5, b, tau5)
        apex = dindex[(name, "apex")]
        faces_d += [(rows[-1][c], rows[-1][c + 1], apex) for c in range(4)]
    lo, hi = _THUMB_ROWS
    base = [palm_rows[i][-1] for i in range(hi, lo - 1, -1)]
    rows = [base] + [[dindex[("thumb", r, c)] for c in range(5)] for r in range(1, _FINGER_ROWS + 1)]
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


def _positions(geo: _Geometry, topo: _Topology) -> np.ndarray:
    v = np.zeros((topo.num_vertices, 3))
    for i, key in enumerate(topo.keys):
        sl = geo.slots[key]
        v[topo.top_index[i]] = sl.top
        v[topo.bottom_index[i]] = sl.bottom
    return v


# ----------------------------------------------------------------------------
# Rig: skinning weights, joint regressor, pose correctives

_MCP_BLEND = 0.012  # half-width (m) of the palm -> proximal phalanx blend
_PIP_BLEND = 0.009
_DIP_BLEND = 0.007
_THUMB_MCP_BLEND = 0.010
_THUMB_IP_BLEND = 0.008
THENAR_REACH = 0.030  # m (in the domain layout) around the thumb's base where the palm follows the thumb


def _vertex_slots(topo: _Topology, geo: _Geometry) -> list[_Slot]:
    """The slot of every 3D vertex (V,)."""
    out: list = [None] * topo.num_vertices
    for i, key in enumerate(topo.keys):
        out[topo.top_index[i]] = geo.slots[key]
        out[topo.bottom_index[i]] = geo.slots[key]
    return out


def _skinning_weights(verts: np.ndarray, slots: list[_Slot], sk: _Skeleton, faces: np.ndarray) -> np.ndarray:
    """(V, 16) smooth skinning weights, rows sum to 1."""
    from egopressure.hand.mesh import mesh_graph_laplacian_smooth

    nv = len(slots)
    w = np.zeros((nv, 16))
    ramp = _smoothstep
    # Lateral partition of unity over the fingers (for palm vertices).
    names = FINGERS_ULNAR_TO_RADIAL
    zs = np.array([sk.finger[n][0][2] for n in names])
    bounds = 0.5 * (zs[1:] + zs[:-1])
    _, mcp_t, ip_t, _ = sk.thumb
    l14 = np.linalg.norm(ip_t - mcp_t)
    for v, sl in enumerate(slots):
        x = verts[v]
        if sl.piece == "palm":
            member = np.ones(len(names))
            for k in range(len(names)):
                lo = ramp((x[2] - bounds[k - 1]) / 0.004) if k > 0 else 1.0
                hi = ramp((x[2] - bounds[k]) / 0.004) if k < len(names) - 1 else 0.0
                member[k] = lo - hi
            for k, name in enumerate(names):
                mcp, d, _ = sk.finger[name]
                u = (x - mcp) @ d
                w[v, anatomy.DIGIT_JOINTS[name][0]] = member[k] * ramp(u / _MCP_BLEND)
            w[v, 0] = 1.0 - w[v, 1:].sum()
        elif sl.piece == "thumb":
            u = sl.u  # from the thumb MCP; negative on the loft rows
            j13 = 1.0 - ramp(u / _THUMB_MCP_BLEND)
            j15 = ramp((u - l14) / _THUMB_IP_BLEND)
            j14 = 1.0 - j13 - j15
            w[v, 13], w[v, 14], w[v, 15] = j13, j14, j15
        else:
            _, _, (lp, lm, _) = sk.finger[sl.piece]
            j1, j2, j3 = anatomy.DIGIT_JOINTS[sl.piece]
            u = sl.u
            w2 = ramp((u - lp) / _PIP_BLEND)
            w3 = ramp((u - lp - lm) / _DIP_BLEND)
            w[v, j1], w[v, j2], w[v, j3] = 1.0 - w2, w2 - w3, w3
    # Thenar and web: a harmonic "thumbness" field on the mesh graph, 1 from
    # the last thumb loft row on, 0 on the fingers, the wrist and the palm
    # far from the thumb's base; the part of the thumb's CMC influence that
    # reaches into the palm. Harmonic, so the thin web's two sides agree.
    thumbness = _thumbness(slots, faces)
    for v, sl in enumerate(slots):
        if sl.piece == "palm":
            free = 1.0 - w[v, 1:13].sum()
            w[v, 13] = thumbness[v] * free
            w[v, 0] = free - w[v, 13]
        elif sl.piece == "thumb" and sl.u < 0.0:
            w[v, 0] = (1.0 - thumbness[v]) * (w[v, 13])
            w[v, 13] = thumbness[v] * w[v, 13]
    w = np.clip(w, 0.0, None)
    w /= w.sum(axis=1, keepdims=True)
    w = mesh_graph_laplacian_smooth(w, faces, iterations=3, step=0.5)
    w[w < 1e-6] = 0.0
    # The open wrist loop moves rigidly with the wrist (a sleeve can attach there).
    wrist_ring = [v for v, sl in enumerate(slots) if sl.piece == "palm" and sl.key[1] == 0]
    w[wrist_ring] = np.eye(16)[0]
    return w / w.sum(axis=1, keepdims=True)


def _thumbness(slots: list[_Slot], faces: np.ndarray) -> np.ndarray:
    """(V,) harmonic field in [0, 1]: 1 on the thumb from its last loft row, 0 far from it."""
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import spsolve

    from egopressure.hand.mesh import unique_edges

    nv = len(slots)
    base = [sl for sl in slots if sl.piece == "palm" and _THUMB_ROWS[0] <= sl.key[1] <= _THUMB_ROWS[1]
            and sl.key[2] == _PALM_ROW_N[sl.key[1]] - 1]
    base_pts = np.array([b.layout for b in base])
    fixed = np.full(nv, np.nan)
    for v, sl in enumerate(slots):
        if sl.piece == "thumb":
            if sl.key[1] == "apex" or sl.key[1] >= len(_THUMB_LOFT):
                fixed[v] = 1.0
        elif sl.piece != "palm":
            fixed[v] = 0.0
        else:
            d = np.min(np.linalg.norm(base_pts - sl.layout, axis=1))
            if d > THENAR_REACH or sl.key[1] == 0:
                fixed[v] = 0.0
    e = unique_edges(faces)
    adj = coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(nv, nv)).tocsr()
    lap = diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
    free = np.isnan(fixed)
    known = np.where(free, 0.0, fixed)
    rhs = -lap[free][:, ~free] @ known[~free]
    sol = spsolve(lap[free][:, free].tocsc(), rhs)
    out = known.copy()
    out[free] = sol
    return np.clip(out, 0.0, 1.0)


def _joint_regressor(verts: np.ndarray, slots: list[_Slot], joints: np.ndarray) -> np.ndarray:
    """(16, V) non-negative rows summing to 1 that reproduce ``joints`` from ``verts``.

    Each joint uses the cross-sections around it; weights solve a
    non-negative least-squares fit with a sum-to-one row and a small pull
    toward uniform weights (so the regressor averages, not picks).
    """
    keys = [sl.key for sl in slots]
    groups: list[list[int]] = [[] for _ in range(16)]
    for v, key in enumerate(keys):
        if key[0] == "palm" and key[1] in (0, 1):
            groups[0].append(v)
    for k, name in enumerate(FINGERS_ULNAR_TO_RADIAL):
        j1, j2, j3 = anatomy.DIGIT_JOINTS[name]
        for v, key in enumerate(keys):
            if key[0] == "palm" and key[1] in (8, 9, _WEB_ROW):
                n = 17
                lo, hi = 4 * k, 4 * k + 4
                if key[1] in _FINGER_ALIGN and lo <= key[2] <= hi and _PALM_ROW_N[key[1]] == n:
                    groups[j1].append(v)
                elif key[1] == _WEB_ROW and lo <= key[2] <= hi:
                    groups[j1].append(v)
            elif key[0] == name and key[1] != "apex":
                if key[1] == 1:
                    groups[j1].append(v)
                if key[1] in (3, 4, 5):
                    groups[j2].append(v)
                if key[1] in (7, 8, 9):
                    groups[j3].append(v)
    lo, hi = _THUMB_ROWS
    for v, key in enumerate(keys):
        if key[0] == "palm" and lo <= key[1] <= hi - 1 and np.linalg.norm(verts[v] - joints[13]) < 0.028:
            groups[13].append(v)  # the CMC joint lies deep in the thenar, among these
        elif key[0] == "thumb" and key[1] != "apex":
            if key[1] in (3, 4, 5):
                groups[14].append(v)
            if key[1] in (7, 8, 9):
                groups[15].append(v)
    reg = np.zeros((16, len(slots)))
    for j, idx in enumerate(groups):
        idx = np.array(sorted(set(idx)))
        pts = verts[idx]
        kk = len(idx)
        lam = 1e-4
        a = np.concatenate([pts.T, 10.0 * np.ones((1, kk)), lam * np.eye(kk)])
        b = np.concatenate([joints[j], [10.0], lam * np.full(kk, 1.0 / kk)])
        sol, _ = nnls(a, b, maxiter=20 * kk)
        reg[j, idx] = sol / sol.sum()
    return reg


def _pose_correctives(verts: np.ndarray, faces: np.ndarray, weights: np.ndarray, parents: np.ndarray,
                      knuckle: float = 0.0020, crease: float = 0.0030, side: float = 0.0010) -> np.ndarray:
    """(V, 3, 135) pose blend shapes around bent joints (m at a 90 deg flexion).

    With n the rest normal, ``g_j = 4 w_j w_parent`` (1 in the middle of joint
    j's skinning blend), dor_j / lat_j its dorsal and flexion axes, phi its
    rotation angle and ``flex = (1 - cos phi + sin_flex) / 2`` (1 at a 90 deg
    flexion, about -0.2 at a 25 deg hyperextension; ``sin_flex`` is the sine
    of the rotation about lat_j), vertex v moves along n by

    ``g_j [knuckle max(0, n.dor_j) flex - crease max(0, -n.dor_j) flex
    + side |n.lat_j| (1 - cos phi)]``:

    a dorsal knuckle bulge, a palmar crease (the flexor side's soft tissue is
    pushed in instead of interpenetrating) and a lateral bulge (volume
    preservation). Every term is linear in the entries of ``R_j - I``, as
    MANO's posedirs require: ``1 - cos phi = -trace(R - I) / 2`` and
    ``sin(phi) k = vee(R - R^T) / 2`` for rotation axis k.
    """
    from egopressure.hand.mesh import vertex_normals

    n = vertex_normals(verts, faces)
    frames = anatomy.joint_frames()
    pd = np.zeros((len(verts), 3, 15, 3, 3))
    for j in range(1, 16):
        g = 4.0 * weights[:, j] * weights[:, parents[j]]
        _, lat, dor = frames[j]
        nd = n @ dor
        flex_amp = knuckle * np.clip(nd, 0.0, None) - crease * np.clip(-nd, 0.0, None)
        cos_amp = 0.5 * flex_amp + side * np.abs(n @ lat)  # per unit of (1 - cos phi)
        sin_amp = 0.5 * flex_amp  # per unit of sin_flex
        trace_coef = -0.5 * (g * cos_amp)[:, None] * n  # per unit of each (R - I)[r, r]
        for r in range(3):
            pd[:, :, j - 1, r, r] += trace_coef
        sin_coef = 0.5 * (g * sin_amp)[:, None] * n
        # sin_flex = lat . vee(R - R^T) / 2; vee(M) = (M21 - M12, M02 - M20, M10 - M01).
        for (r, c), (rr, cc), comp in (((2, 1), (1, 2), 0), ((0, 2), (2, 0), 1), ((1, 0), (0, 1), 2)):
            pd[:, :, j - 1, r, c] += lat[comp] * sin_coef
            pd[:, :, j - 1, rr, cc] -= lat[comp] * sin_coef
    return pd.reshape(len(verts), 3, 135)


# ----------------------------------------------------------------------------
# UV atlas

UV_PALMAR_SHARE = 0.70
"""Target fraction of the UV square's used area given to the palmar chart."""


def _uv_atlas(geo: _Geometry, topo: _Topology) -> tuple[np.ndarray, np.ndarray]:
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
    return _positions(_Geometry(p), topo)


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


PCA_SAMPLES = 6000
PCA_SEED = 0


def articulation_pca() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The synthetic hand's articulation PCA (right hand).

    Returns ``components`` (45, 45), ``mean`` (45,), ``explained`` (45,)
    (cumulative energy fraction, see ``pca.fit_articulation_pca``) and the
    samples' coefficients (N, 45) (MANO's ``hands_coeffs``), from
    PCA_SAMPLES articulations of ``poses.sample_articulations`` (seed PCA_SEED).
    """
    return _articulation_pca()


@functools.lru_cache(maxsize=1)
def _articulation_pca():
    from egopressure.hand.pca import fit_articulation_pca
    from egopressure.hand.poses import sample_articulations

    samples = sample_articulations(np.random.default_rng(PCA_SEED), PCA_SAMPLES)
    comps, mean, explained = fit_articulation_pca(samples)
    coeffs = samples @ comps.T
    for a in (comps, mean, explained, coeffs):
        a.setflags(write=False)
    return comps, mean, explained, coeffs


@functools.lru_cache(maxsize=2)
def synthetic_hand(side: str = "right") -> HandModel:
    """The procedural MANO-format hand for ``side`` ("right" or "left"); see the module docstring.

    Deterministic and cached (the returned model's arrays are read-only).
    """
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    if side == "left":
        return synthetic_hand("right").mirrored().replace(name="synthetic-left")
    geo = _Geometry(ShapeParams())
    topo = _build_topology(geo)
    if topo.num_vertices != NUM_VERTICES or len(topo.faces) != NUM_FACES:
        raise AssertionError(f"synthetic hand has {topo.num_vertices} vertices / {len(topo.faces)} faces")
    verts = _positions(geo, topo)
    slots = _vertex_slots(topo, geo)
    weights = _skinning_weights(verts, slots, geo.sk, topo.faces)
    j_reg = _joint_regressor(verts, slots, geo.sk.joints())
    posedirs = _pose_correctives(verts, topo.faces, weights, anatomy.PARENTS)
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
