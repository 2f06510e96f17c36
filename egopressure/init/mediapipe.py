"""MediaPipe hand landmarks as a second init backend for real images.

The model is `hand_landmark_full.tflite` from the mediapipe 0.10.14 wheel,
converted to ONNX by `tflite2onnx` at build time (`build_mediapipe_onnx`,
`make models`); the converted file is not committed, and nothing is
downloaded at run time. Interface of the converted model: input (1, 3, 224,
224) (or NHWC (1, 224, 224, 3)) RGB in [0, 1]; outputs 63 values (21 x (x, y,
z) in input pixels), hand presence (1, a logit), handedness (1) and 63 world
landmarks (metres).

`HandLandmarker.predict(bgr, window)` runs it on the square crop of a hand
box: a first pass on the axis-aligned crop, then (MediaPipe expects the hand
upright) a second pass on the crop rotated so that the wrist -> middle-finger
MCP direction points up. Landmarks are returned in image pixels, in the
release's 21-keypoint order (MediaPipe's order is the same). The stage
triangulates them over the static views and fits MANO to them
(`egopressure.init.keypoint_fit`).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from egopressure.init.crops import CropWindow
from egopressure.init.sam import ort_session

MEDIAPIPE_VERSION = "0.10.14"
TFLITE_MEMBER = "mediapipe/modules/hand_landmark/hand_landmark_full.tflite"
INPUT_SIZE = 224


@dataclass
class LandmarkResult:
    """`keypoints_2d` (21, 2) image pixels, `presence` in [0, 1], `handedness`
    (the model's raw score), `world` (21, 3) metres (model frame)."""

    keypoints_2d: np.ndarray
    presence: float
    handedness: float
    world: np.ndarray


def rotated_crop_matrix(center: np.ndarray, side: float, angle_rad: float, size: int = INPUT_SIZE) -> np.ndarray:
    """(2, 3) affine map image -> crop pixels of a square of `side` image pixels
    centred at `center`, rotated by `angle_rad` (counter-clockwise in the image)."""
    s = size / side
    c, n = np.cos(angle_rad), np.sin(angle_rad)
    A = s * np.array([[c, n], [-n, c]])
    t = np.array([(size - 1) / 2, (size - 1) / 2]) - A @ np.asarray(center, dtype=np.float64)
    return np.concatenate([A, t[:, None]], 1)


class HandLandmarker:
    """The converted MediaPipe landmark model (see the module docstring)."""

    def __init__(self, path: str | Path, threads: int = 1, two_pass: bool = True):
        self.path = Path(path)
        self.sess = ort_session(path, threads)
        inp = self.sess.get_inputs()[0]
        self._input = inp.name
        self._nchw = len(inp.shape) == 4 and inp.shape[1] == 3
        outs = self.sess.get_outputs()
        sizes = [int(np.prod([d for d in o.shape if isinstance(d, int)])) for o in outs]
        big = [i for i, s in enumerate(sizes) if s == 63]
        small = [i for i, s in enumerate(sizes) if s == 1]
        if len(big) < 1 or len(small) < 1:
            raise ValueError(f"{self.path}: outputs {[o.name for o in outs]} of sizes {sizes} are not MediaPipe's "
                             "hand landmark outputs (63, 1, 1, 63)")
        self._i_screen, self._i_world = big[0], (big[1] if len(big) > 1 else None)
        self._i_presence, self._i_hand = small[0], (small[1] if len(small) > 1 else None)
        self.two_pass = two_pass

    def run_crop(self, rgb224: np.ndarray) -> list[np.ndarray]:
        x = rgb224.astype(np.float32) / 255.0
        x = x.transpose(2, 0, 1)[None] if self._nchw else x[None]
        return self.sess.run(None, {self._input: np.ascontiguousarray(x)})

    def _pass(self, bgr: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        crop = cv2.warpAffine(bgr, M, (INPUT_SIZE, INPUT_SIZE), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
        out = self.run_crop(np.ascontiguousarray(crop[..., ::-1]))
        lm = np.asarray(out[self._i_screen], np.float64).reshape(21, 3)
        Minv = cv2.invertAffineTransform(M)
        uv = lm[:, :2] @ Minv[:, :2].T + Minv[:, 2]
        return uv, out

    def predict(self, bgr: np.ndarray, window: CropWindow) -> LandmarkResult:
        """Landmarks of the hand in `window` of `bgr` (H, W, 3) uint8."""
        c, side = window.center, float(window.side)
        uv, out = self._pass(bgr, rotated_crop_matrix(c, side, 0.0))
        if self.two_pass:
            d = uv[9] - uv[0]
            # Rotate so that wrist -> middle MCP points up (-v) in the crop.
            angle = np.arctan2(d[0], -d[1])
            uv, out = self._pass(bgr, rotated_crop_matrix(c, side, angle))
        pres = float(1.0 / (1.0 + np.exp(-float(np.asarray(out[self._i_presence]).reshape(-1)[0]))))
        hand = float(np.asarray(out[self._i_hand]).reshape(-1)[0]) if self._i_hand is not None else np.nan
        world = np.asarray(out[self._i_world], np.float64).reshape(21, 3) if self._i_world is not None \
            else np.full((21, 3), np.nan)
        return LandmarkResult(uv, pres, hand, world)


def build_mediapipe_onnx(out_dir: str | Path, wheel: str | Path | None = None) -> Path:
    """Build `<out_dir>/hand_landmark_full.onnx` (the `make models` step).

    Fetches the mediapipe wheel with `pip download --no-deps mediapipe==0.10.14`
    (build time only; or uses `wheel` if given), extracts
    `hand_landmark_full.tflite` and converts it with tflite2onnx."""
    import tflite2onnx

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "hand_landmark_full.onnx"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if wheel is None:
            cmd = [sys.executable, "-m", "pip", "download", "--no-deps", f"mediapipe=={MEDIAPIPE_VERSION}",
                   "--only-binary=:all:", "--python-version", "3.11", "--platform", "manylinux_2_17_x86_64",
                   "-d", str(tmp)]
            subprocess.run(cmd, check=True)
            wheels = sorted(tmp.glob("mediapipe-*.whl"))
            if not wheels:
                raise FileNotFoundError(f"pip download left no mediapipe wheel in {tmp}")
            wheel = wheels[0]
        with zipfile.ZipFile(wheel) as z:
            try:
                data = z.read(TFLITE_MEMBER)
            except KeyError:
                raise FileNotFoundError(f"{wheel}: no {TFLITE_MEMBER}") from None
        tfl = tmp / "hand_landmark_full.tflite"
        tfl.write_bytes(data)
        tflite2onnx.convert(str(tfl), str(target))
    return target


__all__ = ["HandLandmarker", "LandmarkResult", "build_mediapipe_onnx", "rotated_crop_matrix"]
