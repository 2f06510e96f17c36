"""Reading the fitting stages' inputs: the `init` stage (SAM-style masks,
HaMeR-style pose, triangulated root) and the outputs of
the calibration and pose stages (layouts: docs/store-layout.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import h5py
import numpy as np

from egopressure.hand.pca import articulation_to_pca
from egopressure.rig.camera import STATIC_TOKENS
from egopressure.stages.contract import StageRef


class FitInputError(ValueError):
    """An upstream stage file lacks a field the fitting needs (names the file and field)."""


def _read(f: h5py.File, name: str, path: str) -> np.ndarray:
    if name not in f:
        raise FitInputError(f"{path}: field {name!r} is missing")
    return f[name][()]


@dataclass
class InitEstimate:
    """The `init` stage's output for T timeline frames and V = 7 static views.

    boxes (T, V, 4) float32 hand box x0, y0, x1, y1 (distorted colour pixels,
    NaN = none); full_pose (T, 48) flat-hand axis-angle; pose_pca (T, n) or
    None; betas (T, 10); transl (T, 3) metres; flags (T,) uint8;
    views_used (T, V) bool the root triangulation's inliers; mask_views
    (T, V) bool the views whose mask init kept (`views_used` for an init
    file without the field); mask_pixels (T, V) int64 mask areas. Masks are
    read per frame and view with `mask(t, v)` ((H, W) uint8 0/1)."""

    path: str
    boxes: np.ndarray
    full_pose: np.ndarray
    pose_pca: np.ndarray | None
    betas: np.ndarray
    transl: np.ndarray
    flags: np.ndarray
    views_used: np.ndarray
    mask_views: np.ndarray
    mask_pixels: np.ndarray

    @staticmethod
    def load(ref: StageRef) -> "InitEstimate":
        p = ref.path
        with h5py.File(p, "r") as f:
            masks = f["masks"] if "masks" in f else None
            if masks is None:
                raise FitInputError(f"{p}: field 'masks' is missing")
            t, v = masks.shape[:2]
            if v != len(STATIC_TOKENS):
                raise FitInputError(f"{p}: masks must have {len(STATIC_TOKENS)} static views, got {v}")
            if "mask_pixels" in f:
                area = f["mask_pixels"][()].astype(np.int64)
            else:
                area = np.zeros((t, v), np.int64)
                for i in range(t):
                    area[i] = masks[i].reshape(v, -1).sum(-1)
            used = f["views_used"][()].astype(bool) if "views_used" in f else np.ones((t, v), bool)
            est = InitEstimate(
                path=p,
                boxes=_read(f, "boxes", p).astype(np.float64),
                full_pose=_read(f, "full_pose", p).astype(np.float64),
                pose_pca=f["pose_pca"][()].astype(np.float64) if "pose_pca" in f else None,
                betas=_read(f, "betas", p).astype(np.float64),
                transl=_read(f, "transl", p).astype(np.float64),
                flags=f["flags"][()] if "flags" in f else np.zeros(t, np.uint8),
                views_used=used,
                mask_views=f["mask_views"][()].astype(bool) if "mask_views" in f else used,
                mask_pixels=area,
            )
        for name, want in (("boxes", (t, v, 4)), ("full_pose", (t, 48)), ("betas", (t, 10)), ("transl", (t, 3)),
                       ("views_used", (t, v)), ("mask_views", (t, v))):
            got = getattr(est, name).shape
            if got != want:
                raise FitInputError(f"{p}: field {name!r} must have shape {want}, got {got}")
        return est

    def __len__(self) -> int:
        return len(self.transl)

    def _file(self) -> h5py.File:
        h = self.__dict__.get("_h5")
        if h is None or not h.id.valid:
            h = self.__dict__["_h5"] = h5py.File(self.path, "r")
        return h

    def close(self) -> None:
        h = self.__dict__.pop("_h5", None)
        if h is not None and h.id.valid:
            h.close()

    def mask(self, t: int, v: int) -> np.ndarray:
        """(H, W) uint8 0/1 hand mask of frame t, static view index v."""
        return self._file()["masks"][t, v]

    def masks(self, t: int) -> np.ndarray:
        """(V, H, W) uint8 masks of frame t."""
        return self._file()["masks"][t]

    def pca(self, components: np.ndarray, n: int) -> np.ndarray:
        """(T, n) PCA coefficients of the articulation (projected from full_pose when needed)."""
        if self.pose_pca is not None and self.pose_pca.shape[1] == n:
            return self.pose_pca
        return articulation_to_pca(self.full_pose[:, 3:], components, n)

    def median_betas(self) -> np.ndarray:
        """(10,) betas, the median over frames with a finite estimate."""
        ok = np.isfinite(self.betas).all(1)
        return np.median(self.betas[ok], axis=0) if ok.any() else np.zeros(self.betas.shape[1])


@dataclass
class Calibration:
    """A β-calibration result (`calibration` stage): the participant's betas."""

    path: str
    betas: np.ndarray
    participant: str
    hand_side: str
    fallback: bool
    key: str

    @staticmethod
    def load(ref: StageRef) -> "Calibration":
        with h5py.File(ref.path, "r") as f:
            return Calibration(ref.path, _read(f, "betas", ref.path).astype(np.float64), str(f.attrs["participant"]),
                               str(f.attrs["hand_side"]), bool(f.attrs.get("fallback", False)), ref.key)


@dataclass
class PoseResult:
    """The pose stage's per-frame output (see docs/store-layout.md `pose`)."""

    full_pose: np.ndarray
    pose_pca: np.ndarray
    transl: np.ndarray
    betas: np.ndarray
    vertices: np.ndarray
    joints: np.ndarray
    normals: np.ndarray
    has_annotation: np.ndarray
    flags: np.ndarray
    hand_side: str
    hand_model: str

    @staticmethod
    def load(ref: StageRef) -> "PoseResult":
        with h5py.File(ref.path, "r") as f:
            g = {k: _read(f, k, ref.path) for k in ("full_pose", "pose_pca", "transl", "betas", "vertices", "joints",
                                                    "normals", "has_annotation", "flags")}
            return PoseResult(**g, hand_side=str(f.attrs["hand_side"]), hand_model=str(f.attrs["hand_model"]))


__all__ = ["Calibration", "FitInputError", "InitEstimate", "PoseResult"]
