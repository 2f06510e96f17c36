"""Head-camera pose from identified markers: PnP on the IR (depth) sensor,
then the colour camera of the same device.

World -> depth sensor (R_d, T_d) comes from PnP with the depth sensor's
intrinsics and distortion (the IR image is the depth sensor's); the colour
camera's pose is world -> colour = depth_to_color @ world -> depth, as the
release stores ego_R, ego_T (P_cam = R P_world + T, metres).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from egopressure.rig.camera import CameraCalibration, Intrinsics, matrix_to_rt, rt_to_matrix
from egopressure.rig.markers import MarkerLayout
from egopressure.tracking.config import PoseConfig
from egopressure.tracking.identify import MarkerIdentification


@dataclass(frozen=True)
class PoseEstimate:
    """One frame's pose.

    - `ok`: the pose exists and its mean reprojection error is within
      `max_reprojection_error_px`; `reason` says why not otherwise.
    - `R_depth` (3, 3), `T_depth` (3,): world -> IR/depth sensor, metres.
    - `R`, `T`: world -> colour camera, metres (the release's ego_R, ego_T).
    - `reprojection_error_px`: mean distance of the identified blobs from
      their markers reprojected with distortion, pixels (NaN if no pose).
    - `n_markers`: markers used.
    """

    ok: bool
    R_depth: np.ndarray
    T_depth: np.ndarray
    R: np.ndarray
    T: np.ndarray
    reprojection_error_px: float
    n_markers: int
    reason: str = ""
    marker_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(n_markers,) the layout rows the pose was solved from (empty when not ok)."""


def _nan_pose(n: int, reason: str, err: float = float("nan")) -> PoseEstimate:
    nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)
    return PoseEstimate(False, nan33, nan3, nan33, nan3, err, n, reason)


def _camera_above_pad(R: np.ndarray, T: np.ndarray) -> bool:
    """The camera centre is on the hand's side of the pad (world z < 0)."""
    return bool((-R.T @ T)[2] < 0)


def reprojection_errors_px(obj: np.ndarray, img: np.ndarray, rvec, tvec, intr: Intrinsics) -> np.ndarray:
    """(K,) distances (pixels) of image points img (K, 2) from object points obj (K, 3)
    projected with rvec, tvec (world -> camera) and the distortion of `intr`."""
    uv, _ = cv2.projectPoints(obj, rvec, tvec, intr.K, intr.dist)
    return np.linalg.norm(uv.reshape(-1, 2) - img, axis=1)


def solve_pnp(object_points: np.ndarray, image_points: np.ndarray, intr: Intrinsics,
              cfg: PoseConfig | None = None) -> tuple[np.ndarray, np.ndarray, float] | None:
    """World -> camera (R (3, 3), T (3,)) metres from >= 4 markers (K, 3)
    metres and their distorted pixels (K, 2), and the mean reprojection error
    in pixels; None when no solution puts the camera above the pad.

    'ippe' solves for the markers' plane (both IPPE solutions are compared);
    'iterative' uses OpenCV's iterative solver. Optionally refined by
    Levenberg-Marquardt on all points.
    """
    cfg = cfg or PoseConfig()
    obj = np.ascontiguousarray(object_points, dtype=np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(image_points, dtype=np.float64).reshape(-1, 2)
    if len(obj) < 4:
        return None
    if cfg.method == "ippe":
        # IPPE wants a plane z = 0: solve in the markers' plane frame
        origin = obj.mean(axis=0)
        _, _, vt = np.linalg.svd(obj - origin)
        B = vt.copy()
        if np.linalg.det(B) < 0:
            B[2] = -B[2]
        local = (obj - origin) @ B.T
        local[:, 2] = 0.0
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(local, img, intr.K, intr.dist, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            return None
        cands = []
        for rvec, tvec in zip(rvecs[:n], tvecs[:n]):
            Rl, _ = cv2.Rodrigues(rvec)
            R = Rl @ B
            T = tvec.reshape(3) - R @ origin
            cands.append((R, T))
    else:
        ok, rvec, tvec = cv2.solvePnP(obj, img, intr.K, intr.dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            return None
        R, _ = cv2.Rodrigues(rvec)
        cands = [(R, tvec.reshape(3))]
    # keep the solution above the pad with the lower reprojection error, then refine it
    best = None
    for R, T in cands:
        if not _camera_above_pad(R, T):
            continue
        rvec, _ = cv2.Rodrigues(R)
        tvec = T.reshape(3, 1).astype(np.float64)
        err = float(reprojection_errors_px(obj, img, rvec, tvec, intr).mean())
        if best is None or err < best[2]:
            best = (rvec, tvec, err)
    if best is None:
        return None
    rvec, tvec, err = best
    if cfg.refine:
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, intr.K, intr.dist, rvec, tvec)
        err = float(reprojection_errors_px(obj, img, rvec, tvec, intr).mean())
    R, _ = cv2.Rodrigues(rvec)
    T = tvec.reshape(3)
    if not _camera_above_pad(R, T):
        return None
    return R, T, err


def estimate_pose(identification: MarkerIdentification, layout: MarkerLayout, calibration: CameraCalibration,
                  cfg: PoseConfig | None = None) -> PoseEstimate:
    """The colour camera's pose (world -> colour) from one frame's identified
    markers, PnP on the IR sensor (`calibration.depth` intrinsics)."""
    cfg = cfg or PoseConfig()
    n = identification.n_markers
    if not identification.ok:
        return _nan_pose(n, f"identification: {identification.reason}")
    sol = solve_pnp(layout.positions[identification.marker_index], identification.points_px, calibration.depth, cfg)
    if sol is None:
        return _nan_pose(n, "PnP found no pose with the camera above the pad")
    R_d, T_d, err = sol
    w2c = np.asarray(calibration.depth_to_color) @ rt_to_matrix(R_d, T_d)
    R, T = matrix_to_rt(w2c)
    if err > cfg.max_reprojection_error_px:
        nan = _nan_pose(n, f"mean reprojection error {err:.2f} px > {cfg.max_reprojection_error_px} px", err)
        return PoseEstimate(False, R_d, T_d, R, T, err, n, nan.reason)
    return PoseEstimate(True, R_d, T_d, R, T, err, n, marker_index=np.asarray(identification.marker_index))
