"""Filling untracked frames: slerp on rotation, linear on the camera position
(paper: "for frames where tracking was lost, spherical linear interpolation
(Slerp) is employed to estimate camera pose").

The translation that is interpolated is the camera centre C = -R^T T (the
head's position in the world), not T itself: T mixes position with rotation,
and interpolating it while the head turns would swing the camera off the
straight path between the two tracked positions. T is recomputed as -R C.
Frames before the first or after the last tracked frame, and frames in gaps
longer than `max_gap_frames`, are never extrapolated: they stay NaN.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def interpolate_poses(R: np.ndarray, T: np.ndarray, tracked: np.ndarray, times: np.ndarray | None = None,
                      max_gap_frames: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fill the untracked frames between tracked ones.

    - `R` (F, 3, 3), `T` (F, 3): world -> camera poses (metres); only rows
      where `tracked` (F,) bool is True are read.
    - `times` (F,): frame times (any unit; default the frame index).
    - `max_gap_frames`: runs of more untracked frames than this are not filled.

    Returns (R (F, 3, 3), T (F, 3), filled (F,) bool): tracked rows unchanged,
    filled rows interpolated, the others NaN.
    """
    R = np.asarray(R, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    tracked = np.asarray(tracked, dtype=bool)
    F = len(tracked)
    t = np.arange(F, dtype=np.float64) if times is None else np.asarray(times, dtype=np.float64)
    R_out = np.full((F, 3, 3), np.nan)
    T_out = np.full((F, 3), np.nan)
    R_out[tracked], T_out[tracked] = R[tracked], T[tracked]
    filled = np.zeros(F, dtype=bool)
    idx = np.nonzero(tracked)[0]
    if len(idx) < 2:
        return R_out, T_out, filled
    inside = np.zeros(F, dtype=bool)
    inside[idx[0]:idx[-1] + 1] = True
    want = inside & ~tracked
    if max_gap_frames is not None:
        gaps = np.diff(idx) - 1  # untracked frames between consecutive tracked ones
        for a, g in zip(idx[:-1], gaps):
            if g > max_gap_frames:
                want[a + 1:a + 1 + g] = False
    q = np.nonzero(want)[0]
    if len(q) == 0:
        return R_out, T_out, filled
    rots = Rotation.from_matrix(R[idx])
    R_q = Slerp(t[idx], rots)(t[q]).as_matrix()
    C = -np.einsum("fji,fj->fi", R[idx], T[idx])  # camera centres, (K, 3)
    C_q = np.stack([np.interp(t[q], t[idx], C[:, k]) for k in range(3)], axis=1)
    R_out[q] = R_q
    T_out[q] = -np.einsum("fij,fj->fi", R_q, C_q)
    filled[q] = True
    return R_out, T_out, filled
