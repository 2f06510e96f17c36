"""Marker identification: which detected IR blob is which marker.

Two paths, both ending in the same verification:

1. The paper's Algorithm "Identify Marker" (supplementary, "Details about
   Active IR Marker"; `egopressure.tracking.marker_rules`), run on the
   undistorted blob centroids when as many blobs as markers were found. Its
   rules (which marker plays which role) are derived from the layout
   itself (`derive_marker_rules`).

2. A hypothesis search for every other case (a marker hidden, a spurious
   blob, a layout without the paper's structure, or a view so oblique that a
   rule flips): every 4-subset of blobs in convex position is matched, in
   cyclic order, against well-spread 4-subsets of the layout (a homography
   keeps convexity and, seen from the upper hemisphere, orientation); each
   match defines a homography (`egopressure.tracking.homography`),
   calibrated cameras prune those that are no rotation, and the rest are
   scored by how many markers they predict on a blob. The best distinct
   hypotheses are refined on their inliers. The layout subsets escalate:
   first a few that stay fully visible with as many hidden markers as the
   blob count suggests, then more, up to every convex subset, until the
   subsets cover every labelling that could beat the best one found (or tie
   it, for few markers), within `max_hypotheses`.

Verification: a labelling is accepted only if the best rigid pose of its
markers (PnP, IPPE, camera above the pad; a homography when no intrinsics are
given) reprojects every labelled blob within `verify_tolerance_px`, and, for
the search, if no different labelling explains as many blobs about as well.
Labellings of few markers (< `unique_markers`) are only accepted after the
search has seen every rival that could explain as many. Ambiguous frames are
rejected, never guessed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from egopressure.rig.camera import Intrinsics
from egopressure.rig.markers import MarkerLayout
from egopressure.tracking.config import IdentificationConfig
from egopressure.tracking.homography import (BasisSet, LayoutModel, apply_homography, convex_quads, fit_homography,
                                             four_subsets, layout_model, projective_basis, rotation_defect)
from egopressure.tracking.marker_rules import PAPER_ROLES, RuleFailure, run_rule_program


# -- results -------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerIdentification:
    """Identified markers of one IR frame.

    - `ok`: True when the labelling was accepted (>= `min_markers`, verified,
      unambiguous); otherwise `reason` says why and the arrays are empty.
    - `marker_index`: (K,) int, rows of the layout.
    - `blob_index`: (K,) int, rows of the input points.
    - `points_px`: (K, 2) float64, the input (distorted) pixel coordinates.
    - `ids`: (K,) the marker ids.
    - `residual_px`: RMS distance (pixels) of the labelled points from the
      verifying homography.
    - `method`: "rules" (the paper's program) or "search".
    """

    ok: bool
    reason: str = ""
    marker_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    blob_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    points_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    ids: tuple[str, ...] = ()
    residual_px: float = float("nan")
    method: str = ""

    @property
    def n_markers(self) -> int:
        return int(len(self.marker_index))

    def as_dict(self) -> dict[str, np.ndarray]:
        """Marker id -> (2,) pixel coordinates."""
        return {i: p for i, p in zip(self.ids, self.points_px)}


def _rejected(reason: str) -> MarkerIdentification:
    return MarkerIdentification(ok=False, reason=reason)

# -- identification ---------------------------------------------------------------------


def _normalise(points_px: np.ndarray, intr: Intrinsics | None) -> tuple[np.ndarray, float]:
    """Distorted pixels (n, 2) -> undistorted normalised camera coordinates and
    the pixel scale sqrt(fx fy); without intrinsics the pixels and scale 1."""
    if intr is None:
        return np.asarray(points_px, dtype=np.float64).reshape(-1, 2), 1.0
    uv = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
    scale = float(np.sqrt(intr.fx * intr.fy))
    if len(uv) == 0:
        return np.zeros((0, 2)), scale
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    return cv2.undistortPoints(uv, intr.K, intr.dist, None, None, None, crit).reshape(-1, 2), scale


_I3 = np.eye(3)


def _verify(model: LayoutModel, m: np.ndarray, b: np.ndarray, X: np.ndarray, rigid: bool,
            eval_rows: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Residuals of labelled points X[b] (normalised / pixel units) under the
    best rigid pose of markers m (IPPE, camera in front, viewing the plane from
    its upper side), or under a homography when not `rigid`. With
    `eval_rows` = (markers, blobs), the pose is fitted on (m, b) and the
    residuals are those of `eval_rows`."""
    em, eb = (m, b) if eval_rows is None else eval_rows
    if not rigid:
        H = fit_homography(model.plane[m], X[b])
        return np.sqrt(np.sum((apply_homography(H, model.plane[em]) - X[eb]) ** 2, axis=1))
    obj = model.plane3[m]
    img = np.ascontiguousarray(X[b]).reshape(-1, 1, 2)
    try:
        n_sol, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, _I3, None, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return np.full(len(em), np.inf)
    best, best_fit = np.full(len(em), np.inf), np.inf
    for rvec, tvec in zip(rvecs[:n_sol], tvecs[:n_sol]):
        R, _ = cv2.Rodrigues(rvec)
        t = tvec.reshape(3)
        # in front of the camera, and seeing the plane from the side its +z normal points away from
        if t[2] <= 0 or R[:, 2] @ t <= 0:
            continue
        pc = obj @ R.T + t
        if np.any(pc[:, 2] <= 0):
            continue
        fit = float(np.sum((pc[:, :2] / pc[:, 2:] - X[b]) ** 2))
        if fit < best_fit:
            pe = model.plane3[em] @ R.T + t
            with np.errstate(divide="ignore", invalid="ignore"):
                best = np.sqrt(np.sum((pe[:, :2] / pe[:, 2:] - X[eb]) ** 2, axis=1))
            best, best_fit = np.where(np.isfinite(best), best, np.inf), fit
    return best


def _verified(model: LayoutModel, m: np.ndarray, b: np.ndarray, X: np.ndarray, tol: float, rigid: bool,
              min_markers: int, conspicuous: float):
    """Accept a labelling: every residual within `tol`, and a point with a
    conspicuous residual (> conspicuous x tol) must also be predicted within
    `tol` by the pose of the others (a spurious blob in place of a hidden
    marker can pull the fit towards itself). Failing points are dropped, at
    most twice. Returns (m, b, residuals) or None."""
    for _ in range(3):
        if len(m) < min_markers:
            return None
        res = _verify(model, m, b, X, rigid)
        if res.max() > tol:
            worst = int(np.argmax(res))
            m, b = np.delete(m, worst), np.delete(b, worst)
            continue
        worst = int(np.argmax(res))
        if res[worst] <= conspicuous * tol or len(m) <= min_markers:
            return m, b, res
        others = np.arange(len(m)) != worst
        loo = _verify(model, m[others], b[others], X, rigid, (m[[worst]], b[[worst]]))
        if loo[0] <= tol:
            return m, b, res
        m, b = m[others], b[others]
    return None


def _accept(m, b, points_px, layout, rms_px, method) -> MarkerIdentification:
    m = np.asarray(m, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    order = np.argsort(m)
    m, b = m[order], b[order]
    return MarkerIdentification(ok=True, marker_index=m, blob_index=b,
                                points_px=np.asarray(points_px, dtype=np.float64)[b],
                                ids=tuple(layout.ids[r] for r in m), residual_px=float(rms_px), method=method)


def identify_markers(points_px: np.ndarray, layout: MarkerLayout, intrinsics: Intrinsics | None = None,
                     cfg: IdentificationConfig | None = None) -> MarkerIdentification:
    """Label detected marker blobs.

    - `points_px`: (n, 2) blob centroids, distorted pixel coordinates (u, v),
      most confident first (only the first `max_candidates` are searched).
    - `layout`: the marker layout (near-planar).
    - `intrinsics`: the IR camera's intrinsics and distortion. The points are
      undistorted, hypotheses must look like a rigid pose and labellings are
      verified by PnP. Without, points are taken as ideal pixels and
      labellings are verified by a homography.

    Returns a `MarkerIdentification`: ok with >= `min_markers` verified,
    unambiguous labels, or not ok with the reason.
    """
    cfg = cfg or IdentificationConfig()
    P = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    if len(P) < cfg.min_markers:
        return _rejected(f"{len(P)} blobs, fewer than min_markers = {cfg.min_markers}")
    if len(layout) < cfg.min_markers:
        return _rejected(f"the layout has {len(layout)} markers, fewer than min_markers = {cfg.min_markers}")
    X, scale = _normalise(P, intrinsics)
    model = layout_model(layout, cfg.basis_quadruples, cfg.min_quad_shape)
    tol = cfg.verify_tolerance_px / scale

    # 1. the paper's program, when every marker (and nothing else) was found
    if model.rules is not None and len(X) == len(layout):
        try:
            roles = run_rule_program(X, model.rules)[0]
        except RuleFailure:
            roles = None
        if roles is not None:
            m = np.array([model.rules.roles[r] for r in PAPER_ROLES])
            b = np.array([roles[r] for r in PAPER_ROLES])
            out = _verified(model, m, b, X, tol, intrinsics is not None, len(layout), cfg.conspicuous_fraction)
            if out is not None:
                return _accept(out[0], out[1], P, layout, np.sqrt(np.mean(out[2] ** 2)) * scale, "rules")

    # 2. the verified hypothesis search
    return _search(P, X, scale, layout, model, intrinsics is not None, cfg)


def _unique_match(pred: np.ndarray, X: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest blob (n) of each predicted marker (N, 2) within `tol`, one
    marker per blob (the closer wins): (marker rows, blob rows)."""
    d2 = np.sum((pred[:, None, :] - X[None]) ** 2, axis=-1)
    d2 = np.where(np.isfinite(d2), d2, np.inf)
    nb = np.argmin(d2, axis=1)
    dm = d2[np.arange(len(pred)), nb]
    m = np.nonzero(dm <= tol * tol)[0]
    b = nb[m]
    if len(np.unique(b)) < len(b):
        keep = np.ones(len(m), bool)
        for blob in np.unique(b):
            rows = np.nonzero(b == blob)[0]
            if len(rows) > 1:
                keep[rows[rows != rows[np.argmin(dm[m[rows]])]]] = False
        m, b = m[keep], b[keep]
    return m, b


def _refine(m: np.ndarray, b: np.ndarray, model: LayoutModel, Xc: np.ndarray, tol: float, rigid: bool,
            cfg: IdentificationConfig):
    """Grow a hypothesis: fit a homography on its matches, re-match within
    `tol` (a few rounds), then verify (`_verified`).
    Returns (marker rows, blob rows, residuals) or None."""
    for _ in range(3):
        if len(m) < 4:
            return None
        H = fit_homography(model.plane[m], Xc[b])
        m2, b2 = _unique_match(apply_homography(H, model.plane), Xc, tol)
        if np.array_equal(m2, m) and np.array_equal(b2, b):
            break
        m, b = m2, b2
    return _verified(model, m, b, Xc, tol, rigid, cfg.min_markers, cfg.conspicuous_fraction)


def _search(P, X, scale, layout, model: LayoutModel, rigid: bool, cfg: IdentificationConfig) -> MarkerIdentification:
    Xc = X[: cfg.max_candidates]
    n, N = len(Xc), len(model.plane)
    img_quads, _ = convex_quads(Xc, four_subsets(n), cfg.min_quad_shape)
    if len(img_quads) == 0:
        return _rejected("no 4 blobs in convex position")
    if len(model.complete.rows) == 0:
        return _rejected("the layout has no 4 markers in convex position")
    search_tol, tol = cfg.search_tolerance_px / scale, cfg.verify_tolerance_px / scale
    max_cover = N - 4
    Bimg = projective_basis(Xc[img_quads])  # (Q, 3, 3)

    # Escalating search. Cover c: the layout quads leave one fully visible
    # whenever at most c markers are hidden. Start from the hidden count the
    # blob count suggests; when the best labelling explains k markers, a
    # better one would have at most N - k - 1 hidden markers, and an equally
    # good rival N - k: search until that cover is done (rivals only matter
    # for k < unique_markers; with more points a rival is no longer credible).
    finals: dict[tuple, tuple[int, float, np.ndarray, np.ndarray]] = {}
    cover, done = int(np.clip(N - n, 1, max_cover)), 0
    while True:
        basis = model.basis(cover)
        if done and len(img_quads) * len(basis.rows) > cfg.max_hypotheses:
            break
        _search_stage(Bimg, basis, model, Xc, search_tol, tol, rigid, cfg, finals)
        done = cover
        k = max((f[0] for f in finals.values()), default=0)
        need = N - k if k < cfg.unique_markers else N - k - 1
        if need <= done or done >= max_cover:
            break
        cover = min(need, max_cover)
    if not finals:
        return _rejected(f"no labelling of >= {cfg.min_markers} markers verified")
    ranked = sorted(finals.values(), key=lambda f: (-f[0], f[1]))
    best = ranked[0]
    if best[0] < cfg.unique_markers and N - best[0] > done:
        return _rejected(f"{best[0]} markers labelled but rivals could not be ruled out "
                         f"(search capped at max_hypotheses = {cfg.max_hypotheses})")
    # few points: any verified rival is a credible alternative; more: only a
    # rival that explains the points about as well
    ratio = cfg.ambiguity_ratio if best[0] >= cfg.unique_markers else np.inf
    rivals = [f for f in ranked[1:] if f[0] == best[0] and f[1] < ratio * best[1]]
    if rivals:
        return _rejected(f"ambiguous: {len(rivals) + 1} labellings explain {best[0]} markers equally well")
    return _accept(best[2], best[3], P, layout, best[1] * scale, "search")


def _search_stage(Bimg, basis: BasisSet, model: LayoutModel, Xc, search_tol, tol, rigid, cfg, finals) -> None:
    """Score every (blob quad, layout quad, cyclic shift) homography; refine
    the best distinct ones into `finals` {labelling: (count, rms, m, b)}."""
    if len(basis.rows) == 0:
        return
    # H[q, h] = Bimg[q] @ inv[h], written out (faster than einsum for 3 x 3)
    A, Bi = Bimg[:, None, :, :, None], basis.inv[None, :, None, :, :]
    H = (A * Bi).sum(axis=3).reshape(-1, 3, 3)
    defect = np.zeros(len(H))
    if rigid:
        defect = rotation_defect(H)
        keep = defect <= cfg.max_rotation_defect
        H, defect = H[keep], defect[keep]
    if len(H) == 0:
        return
    K, N, n = len(H), len(model.plane), len(Xc)
    pred = apply_homography(H, model.plane)  # (K, N, 2)
    flat = pred.reshape(-1, 2)
    d2 = (np.sum(flat * flat, axis=1)[:, None] - 2.0 * flat @ Xc.T + np.sum(Xc * Xc, axis=1)[None]).reshape(K, N, n)
    d2 = np.where(np.isfinite(d2), d2, np.inf)
    nb = np.argmin(d2, axis=2)
    dmin = np.take_along_axis(d2, nb[..., None], axis=2)[..., 0]
    inl = dmin <= search_tol * search_tol
    count = inl.sum(axis=1)
    cost = np.where(inl, dmin, 0.0).sum(axis=1) / np.maximum(count, 1)
    keys = np.where(inl, nb, -1)
    # most inliers first; among equals the most rigid-looking (with only the
    # four basis points as inliers, the rotation defect is the only evidence)
    order = np.lexsort((cost, defect, -count))
    order = order[count[order] >= cfg.min_markers]
    if len(order) == 0:
        return
    # distinct labellings, each row encoded as one integer (blob + 1 in base n + 1)
    if N * np.log2(n + 1) < 62:
        code = (keys[order] + 1) @ ((n + 1) ** np.arange(N, dtype=np.int64))
        _, first = np.unique(code, return_index=True)
    else:
        _, first = np.unique(keys[order], axis=0, return_index=True)
    labelled = [np.full(N, -1) for _ in finals]
    for arr, (_, _, m, b) in zip(labelled, finals.values()):
        arr[m] = b
    refined = 0
    best = max((f[0] for f in finals.values()), default=0)
    for k in order[np.sort(first)]:
        # candidates come by decreasing inlier count: stop when none can rival the best
        if refined >= cfg.max_refinements or count[k] + cfg.refine_slack < best:
            break
        key = keys[k]
        # a hypothesis that agrees with a verified labelling on all its inliers adds nothing
        if any(np.all((key < 0) | (key == arr)) for arr in labelled):
            continue
        refined += 1
        m, b = _unique_match(pred[k], Xc, search_tol)
        out = _refine(m, b, model, Xc, tol, rigid, cfg)
        if out is not None:
            m, b, res = out
            finals[tuple(zip(m.tolist(), b.tolist()))] = (len(m), float(np.sqrt(np.mean(res**2))), m, b)
            arr = np.full(N, -1)
            arr[m] = b
            labelled.append(arr)
            best = max(best, len(m))
