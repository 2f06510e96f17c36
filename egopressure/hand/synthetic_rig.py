"""The synthetic hand's rig: skinning weights, joint regressor and pose
correctives (MANO's ``weights``, ``J_regressor`` and ``posedirs``), computed
from the generator's slots (`egopressure.hand.synthetic_geometry`) and
assembled into the `HandModel` by `egopressure.hand.synthetic`, whose
docstring describes them ("Joints: ..."). Units: metres. The underscored
names are internal to this module.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

from egopressure.hand import anatomy
from egopressure.hand.synthetic_geometry import (FINGER_ALIGN, FINGERS_ULNAR_TO_RADIAL, PALM_ROW_N, THUMB_BASE_ROWS,
                                                 THUMB_LOFT, WEB_ROW, RestSkeleton, Slot, smoothstep)

# ----------------------------------------------------------------------------
# Rig: skinning weights, joint regressor, pose correctives

_MCP_BLEND = 0.012  # half-width (m) of the palm -> proximal phalanx blend
_PIP_BLEND = 0.009
_DIP_BLEND = 0.007
_THUMB_MCP_BLEND = 0.010
_THUMB_IP_BLEND = 0.008
THENAR_REACH = 0.030  # m (in the domain layout) around the thumb's base where the palm follows the thumb


def skinning_weights(verts: np.ndarray, slots: list[Slot], sk: RestSkeleton, faces: np.ndarray) -> np.ndarray:
    """(V, 16) smooth skinning weights, rows sum to 1."""
    from egopressure.hand.mesh import mesh_graph_laplacian_smooth

    nv = len(slots)
    w = np.zeros((nv, 16))
    ramp = smoothstep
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


def _thumbness(slots: list[Slot], faces: np.ndarray) -> np.ndarray:
    """(V,) harmonic field in [0, 1]: 1 on the thumb from its last loft row, 0 far from it."""
    from scipy.sparse import coo_matrix, diags
    from scipy.sparse.linalg import spsolve

    from egopressure.hand.mesh import unique_edges

    nv = len(slots)
    base = [sl for sl in slots if sl.piece == "palm" and THUMB_BASE_ROWS[0] <= sl.key[1] <= THUMB_BASE_ROWS[1]
            and sl.key[2] == PALM_ROW_N[sl.key[1]] - 1]
    base_pts = np.array([b.layout for b in base])
    fixed = np.full(nv, np.nan)
    for v, sl in enumerate(slots):
        if sl.piece == "thumb":
            if sl.key[1] == "apex" or sl.key[1] >= len(THUMB_LOFT):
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


def joint_regressor(verts: np.ndarray, slots: list[Slot], joints: np.ndarray) -> np.ndarray:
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
            if key[0] == "palm" and key[1] in (8, 9, WEB_ROW):
                n = 17
                lo, hi = 4 * k, 4 * k + 4
                if key[1] in FINGER_ALIGN and lo <= key[2] <= hi and PALM_ROW_N[key[1]] == n:
                    groups[j1].append(v)
                elif key[1] == WEB_ROW and lo <= key[2] <= hi:
                    groups[j1].append(v)
            elif key[0] == name and key[1] != "apex":
                if key[1] == 1:
                    groups[j1].append(v)
                if key[1] in (3, 4, 5):
                    groups[j2].append(v)
                if key[1] in (7, 8, 9):
                    groups[j3].append(v)
    lo, hi = THUMB_BASE_ROWS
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


def pose_correctives(verts: np.ndarray, faces: np.ndarray, weights: np.ndarray, parents: np.ndarray,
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
