"""HaMeR-style hand pose regressor, run through onnxruntime.

Interface (HaMeR's): input a 256 x 256 hand crop (`image` (1, 3, 256, 256)
float32, RGB, ImageNet-normalised), right hands only - a left hand's crop is
mirrored left-right first and the answer mirrored back. Outputs (names
configurable, shapes recognised):

- `global_orient` (1, 1, 3, 3) rotation matrix or (1, 3) axis-angle: MANO's
  root orientation in the camera frame;
- `hand_pose` (1, 15, 3, 3) or (1, 45): the 15 joint rotations, flat-hand
  convention;
- `betas` (1, 10);
- `pred_cam` (1, 3): the weak-perspective camera [s, tx, ty] of the crop;
- optionally `pred_keypoints_2d` (1, 21, 2): keypoints in normalised crop
  coordinates ([-0.5, 0.5], `egopressure.init.crops`); when absent they are
  computed from the MANO forward and the crop camera, as HaMeR does.

The crop camera: HaMeR renders with a nominal focal length of 5000 px for
the 256-pixel crop, the hand at depth tz = 2 f / (256 s). `crop_to_camera`
replaces it by the real camera: with the box centre c and side b in image
pixels and the camera's fx, fy, cx, cy, the MANO translation in the camera
frame is

    tz = 2 fx / (b s),  tx = tx_crop + (c_x - cx) tz / fx,  ty = ty_crop + (c_y - cy) tz / fy,

so that camera-frame vertices = LBS(betas, pose) + transl.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from egopressure.hand.model import mirror_axis_angle
from egopressure.init.crops import CropWindow, imagenet_tensor, resize_crop
from egopressure.init.sam import ort_session

HAMER_FOCAL_PX = 5000.0
"""HaMeR's nominal focal length for its 256-pixel crop."""
HAMER_INPUT = 256


@dataclass
class HandEstimate:
    """One view's hand estimate, camera frame (metres, radians).

    - `global_orient` (3,), `hand_pose` (45,) axis-angle, flat-hand convention,
      for the hand's own side (a left hand's answer is already mirrored back);
    - `betas` (10,); `transl` (3,): camera-frame vertices = LBS + transl;
    - `pred_cam` (3,) [s, tx, ty] of the (unflipped) crop;
    - `keypoints_2d` (21, 2) image pixels; `side`.
    """

    global_orient: np.ndarray
    hand_pose: np.ndarray
    betas: np.ndarray
    transl: np.ndarray
    pred_cam: np.ndarray
    keypoints_2d: np.ndarray
    side: str

    @property
    def full_pose(self) -> np.ndarray:
        """(48,) global orientation then articulation."""
        return np.concatenate([self.global_orient, self.hand_pose])


def _to_axis_angle(x: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.size == n * 9:
        return Rotation.from_matrix(a.reshape(n, 3, 3)).as_rotvec().reshape(-1)
    if a.size == n * 3:
        return a.reshape(-1)
    raise ValueError(f"rotation output of {a.size} values: expected {n} rotation matrices or axis-angles")


def crop_to_camera(pred_cam: np.ndarray, window: CropWindow, fx: float, fy: float, cx: float, cy: float
                   ) -> np.ndarray:
    """Weak-perspective crop camera [s, tx, ty] -> camera-frame MANO translation (3,) m."""
    s, tx, ty = (float(v) for v in pred_cam)
    b = float(window.side)
    c = window.center
    tz = 2.0 * fx / (b * max(s, 1e-9))
    return np.array([tx + (c[0] - cx) * tz / fx, ty + (c[1] - cy) * tz / fy, tz])


def camera_to_crop(transl: np.ndarray, window: CropWindow, fx: float, fy: float, cx: float, cy: float
                   ) -> np.ndarray:
    """Inverse of `crop_to_camera`: camera-frame translation (3,) -> [s, tx, ty]."""
    t = np.asarray(transl, dtype=np.float64)
    b = float(window.side)
    c = window.center
    s = 2.0 * fx / (b * t[2])
    return np.array([s, t[0] - (c[0] - cx) * t[2] / fx, t[1] - (c[1] - cy) * t[2] / fy])


def weak_perspective_keypoints(keypoints_model: np.ndarray, pred_cam: np.ndarray,
                               focal: float = HAMER_FOCAL_PX, size: int = HAMER_INPUT) -> np.ndarray:
    """HaMeR's crop projection: model-frame keypoints (21, 3) m -> normalised crop coordinates (21, 2)."""
    s, tx, ty = (float(v) for v in pred_cam)
    tz = 2.0 * focal / (size * max(s, 1e-9))
    p = np.asarray(keypoints_model, dtype=np.float64) + np.array([tx, ty, tz])
    return (focal / size) * p[:, :2] / p[:, 2:3]


class HandRegressor:
    """Runs a HaMeR-format ONNX regressor on crops of full images."""

    def __init__(self, path: str | Path, threads: int = 1, output_names: dict[str, str] | None = None,
                 hand_models: dict | None = None):
        self.path = Path(path)
        self.sess = ort_session(path, threads)
        inp = self.sess.get_inputs()[0]
        self._input = inp.name
        shape = inp.shape
        self.input_size = int(shape[-1]) if isinstance(shape[-1], int) else HAMER_INPUT
        names = {"global_orient": "global_orient", "hand_pose": "hand_pose", "betas": "betas",
                 "pred_cam": "pred_cam", "pred_keypoints_2d": "pred_keypoints_2d"}
        names.update(output_names or {})
        have = [o.name for o in self.sess.get_outputs()]
        missing = [names[k] for k in ("global_orient", "hand_pose", "betas", "pred_cam") if names[k] not in have]
        if missing:
            raise ValueError(f"{self.path}: regressor outputs {have} lack {missing} (set the output names in the config)")
        self.names = names
        self._have = have
        self._hand_models = hand_models or {}

    def run_crop(self, crop256_bgr: np.ndarray) -> dict[str, np.ndarray]:
        """Raw outputs for one (256, 256, 3) BGR crop (right-hand convention)."""
        out = self.sess.run(None, {self._input: imagenet_tensor(crop256_bgr)})
        return dict(zip(self._have, out))

    def _layer(self, side: str):
        if side not in self._hand_models:
            from egopressure.hand.lbs import HandLayer
            from egopressure.hand.synthetic import synthetic_hand

            self._hand_models[side] = HandLayer(synthetic_hand(side))
        m = self._hand_models[side]
        return m if hasattr(m, "forward") else None

    def predict(self, bgr: np.ndarray, window: CropWindow, side: str, fx: float, fy: float, cx: float,
                cy: float) -> HandEstimate:
        """Estimate the hand in `window` of the image `bgr` (H, W, 3) (see module docstring)."""
        if side not in ("right", "left"):
            raise ValueError(f"hand side must be 'right' or 'left', got {side!r}")
        flip = side == "left"
        crop = resize_crop(window.extract(bgr), self.input_size, flip=flip)
        raw = self.run_crop(crop)
        go = _to_axis_angle(raw[self.names["global_orient"]], 1)
        hp = _to_axis_angle(raw[self.names["hand_pose"]], 15)
        betas = np.asarray(raw[self.names["betas"]], np.float64).reshape(-1)[:10]
        cam = np.asarray(raw[self.names["pred_cam"]], np.float64).reshape(3).copy()
        kname = self.names["pred_keypoints_2d"]
        if kname in raw:
            kp = np.asarray(raw[kname], np.float64).reshape(21, 2).copy()
        else:
            kp = self._project(go, hp, betas, cam)
        if flip:
            # The crop was mirrored: a right hand seen in the mirror is the left hand.
            go, hp = mirror_axis_angle(go), mirror_axis_angle(hp)
            cam[1] = -cam[1]
            kp[:, 0] = -kp[:, 0]
        transl = crop_to_camera(cam, window, fx, fy, cx, cy)
        return HandEstimate(go, hp, betas, transl, cam, window.from_norm(kp), side)

    def _project(self, go, hp, betas, cam) -> np.ndarray:
        import torch

        layer = self._layer("right")
        with torch.no_grad():
            o = layer(torch.as_tensor(betas[None], dtype=torch.float64),
                      torch.as_tensor(np.concatenate([go, hp])[None], dtype=torch.float64))
        return weak_perspective_keypoints(o.keypoints[0].numpy(), cam)


__all__ = ["HAMER_FOCAL_PX", "HandEstimate", "HandRegressor", "camera_to_crop", "crop_to_camera",
           "weak_perspective_keypoints"]
