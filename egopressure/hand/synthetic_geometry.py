"""The synthetic hand's generator geometry: shape parameters, the rest
skeleton and the rounded cross-sections that place every slot of the
planar hand domain D in 3D (a dorsal and a palmar copy) and in D's 2D
layout (z, s).

Canonical frame, the domain D and its cross-sections: see
`egopressure.hand.synthetic`, which numbers the slots into the mesh and
assembles the `HandModel`; the rig (skinning, joint regressor, pose
correctives) is `egopressure.hand.synthetic_rig`. Units: metres. The
public names here are what those two modules build on; the underscored
ones are internal to this module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from egopressure.hand import anatomy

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


FINGERS_ULNAR_TO_RADIAL = ("pinky", "ring", "middle", "index")

# Palm rows: distance s along the hand (m) and number of columns (incl. rims).
PALM_ROW_S = np.array([-0.006, 0.002, 0.0122, 0.0224, 0.0326, 0.0428, 0.0530, 0.0650, 0.0765, 0.0870])
PALM_ROW_N = (9, 11, 13, 13, 13, 15, 15, 17, 17, 17)
THUMB_BASE_ROWS = (1, 6)  # palm rows whose radial rims bound the thumb's base
DIGIT_ROWS = 12  # cross-section rows of each finger's and the thumb's strip (before its tip apex)
THUMB_LOFT = (0.25, 0.5, 0.75)  # thumb rows 1..3 between the base and the MCP ring
WEB_ROW = len(PALM_ROW_S)  # row 10: the web row, built from the finger bases
FINGER_ALIGN = {7: 0.4, 8: 0.75, 9: 1.0}  # palm rows whose columns follow the fingers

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


def smoothstep(x):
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
class Slot:
    key: tuple
    top: np.ndarray  # (3,) dorsal copy
    bottom: np.ndarray  # (3,) palmar copy (== top for rim slots)
    layout: np.ndarray  # (2,) position in the planar domain D: (z, s)
    shared: bool  # on D's outline: one 3D vertex
    piece: str  # "palm", a finger name or "thumb"
    u: float = 0.0  # axial coordinate along the digit from its first joint (m)


class RestSkeleton:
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


def _finger_profile(name, u, sk: RestSkeleton):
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
    plate = smoothstep((u - (lp + lm + 0.004)) / 0.003)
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


class HandGeometry:
    """All slots of the hand for one set of shape parameters."""

    def __init__(self, p: ShapeParams):
        self.p = p
        self.sk = RestSkeleton(p)
        self.slots: dict[tuple, Slot] = {}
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
        self.slots[key] = Slot(key, np.asarray(top, float), np.asarray(bottom, float),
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
            self._add(("palm", WEB_ROW, j), sv if shared else t, sv if shared else b, lay, shared, "palm")
        self.row_tau[WEB_ROW] = t_web

        mcp_s = {n: -sk.finger[n][0][0] for n in names}
        mcp_z = {n: sk.finger[n][0][2] for n in names}
        lo, hi = THUMB_BASE_ROWS
        s_web = np.array([-c[0][0] for c in web_cols])  # the web row follows the fingers' MCP arc
        for i, (s0, n) in enumerate(zip(PALM_ROW_S, PALM_ROW_N)):
            s = np.full(n, s0 * p.palm_length)
            if i in FINGER_ALIGN:
                # Knuckle rows curve with the MCP arc too (the little finger's sits lower).
                s = s + 0.9 * FINGER_ALIGN[i] * (s_web - s_web.max())
            zu, zr, yc, hd, hp = self._palm_tables(s)
            tau = np.linspace(-1.0, 1.0, n)
            opened = lo < i < hi
            t = np.sin(tau * np.pi / 2.0)
            if opened:
                t = np.where(tau > 0, tau, t)
            if i in FINGER_ALIGN:
                t_al = np.interp(np.linspace(0, 1, n), np.linspace(0, 1, 17), t_web)
                t = (1 - FINGER_ALIGN[i]) * t + FINGER_ALIGN[i] * t_al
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
                wgt = np.where(tau > 0, smoothstep(2.0 * tau - 1.0), 0.0)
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
        lo, hi = THUMB_BASE_ROWS
        return -1.0 + 2.0 * (i - lo) / (hi - lo)

    # -- thumb ---------------------------------------------------------
    def _thumb(self):
        p, sk = self.p, self.sk
        cmc, mcp, ip, tip = sk.thumb
        frames = anatomy.joint_frames()
        f13, f14, f15 = frames[13], frames[14], frames[15]
        lo, hi = THUMB_BASE_ROWS
        # Base ring, resampled at the 5 thumb columns (c0 at the web, c4 proximal).
        base = [self.slots[("palm", i, PALM_ROW_N[i] - 1)] for i in range(hi, lo - 1, -1)]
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
            plate = smoothstep((u - (l14 + 0.004)) / 0.003)
            return w, hd_ * (1.0 - _NAIL_FLATTEN * plate), hp_, 1.0 + _NAIL_SHOULDER * plate

        rows = []  # (top, bottom, layout, u)
        f_mcp = _frame_slerp(f13, f14, 0.5)
        w, hd_, hp_, nail = dims(0.0)
        mcp_ring = ring(mcp, f_mcp, w, hd_, hp_)
        cen_b = 0.5 * (base_top + base_bot)
        for f in THUMB_LOFT:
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
        assert len(rows) == DIGIT_ROWS
        for r, (top, bot, lay, u) in enumerate(rows, start=1):
            for c in range(5):
                shared = c in (0, 4)
                t = 0.5 * (top[c] + bot[c]) if shared else top[c]
                b = t if shared else bot[c]
                self._add(("thumb", r, c), t, b, lay[c], shared, "thumb", u)
        apex = tip - 0.25 * rho * f15[2]
        self._add(("thumb", "apex"), apex, apex, [apex[2], -apex[0]], True, "thumb", l14 + l15)

