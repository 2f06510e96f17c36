"""Hand crops: the square image window around a hand box that both init
models read, and the maps between crop and image pixels.

A box is (x0, y0, x1, y1) in colour pixels (OpenCV convention: pixel (u, v)
has its centre at (u, v), so a box around pixels a..b spans a - 0.5 .. b + 0.5).
The crop is the square of side `scale * max(w, h)` centred on the box, rounded
to whole pixels (`CropWindow`: integer origin and side), so a mask computed in
the crop pastes back into the image pixel for pixel. Parts of the window
outside the image are filled with the border pixels (`cv2.BORDER_REPLICATE`).

Normalised crop coordinates (HaMeR's convention for keypoints) run from -0.5
at the window's left/top edge to +0.5 at its right/bottom edge:
`image = origin - 0.5 + (norm + 0.5) * side`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class CropWindow:
    """A square window of an image: pixels x0 .. x0 + side - 1, y0 .. y0 + side - 1."""

    x0: int
    y0: int
    side: int

    @staticmethod
    def around_box(box: np.ndarray, scale: float, min_side: int = 16) -> "CropWindow":
        """The window of side round(scale * max(w, h)) centred on `box` (4,) pixels."""
        box = np.asarray(box, dtype=np.float64)
        if box.shape != (4,) or not np.all(np.isfinite(box)) or box[2] <= box[0] or box[3] <= box[1]:
            raise ValueError(f"box must be finite (x0, y0, x1, y1) with x1 > x0, y1 > y0, got {box}")
        side = max(int(min_side), int(round(scale * max(box[2] - box[0], box[3] - box[1]))))
        cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
        # Pixel centres x0 .. x0 + side - 1 span [x0 - 0.5, x0 + side - 0.5]: centred on cx.
        x0 = int(np.floor(cx + 0.5 - side / 2 + 0.5))
        y0 = int(np.floor(cy + 0.5 - side / 2 + 0.5))
        return CropWindow(x0, y0, side)

    @property
    def center(self) -> np.ndarray:
        """(2,) window centre in image pixels."""
        return np.array([self.x0 + (self.side - 1) / 2, self.y0 + (self.side - 1) / 2])

    def extract(self, image: np.ndarray) -> np.ndarray:
        """(side, side, ...) pixels of `image` (H, W, ...) under the window (border replicated)."""
        H, W = image.shape[:2]
        a, b = max(self.x0, 0), min(self.x0 + self.side, W)
        c, d = max(self.y0, 0), min(self.y0 + self.side, H)
        if a >= b or c >= d:
            raise ValueError(f"crop window {self} does not overlap the {W} x {H} image")
        part = image[c:d, a:b]
        pads = (c - self.y0, self.y0 + self.side - d, a - self.x0, self.x0 + self.side - b)
        if any(pads):
            part = cv2.copyMakeBorder(np.ascontiguousarray(part), *pads, cv2.BORDER_REPLICATE)
        return part

    def paste(self, crop: np.ndarray, shape: tuple[int, int], fill=0) -> np.ndarray:
        """An (H, W) array `fill` everywhere but under the window, where it holds `crop` (side, side)."""
        out = np.full(shape, fill, dtype=crop.dtype)
        H, W = shape
        a, b = max(self.x0, 0), min(self.x0 + self.side, W)
        c, d = max(self.y0, 0), min(self.y0 + self.side, H)
        if a < b and c < d:
            out[c:d, a:b] = crop[c - self.y0:d - self.y0, a - self.x0:b - self.x0]
        return out

    def to_norm(self, uv: np.ndarray) -> np.ndarray:
        """Image pixels (..., 2) -> normalised crop coordinates (..., 2) in [-0.5, 0.5]."""
        o = np.array([self.x0, self.y0], dtype=np.float64)
        return (np.asarray(uv, dtype=np.float64) - o + 0.5) / self.side - 0.5

    def from_norm(self, norm: np.ndarray) -> np.ndarray:
        """Normalised crop coordinates (..., 2) -> image pixels (..., 2)."""
        o = np.array([self.x0, self.y0], dtype=np.float64)
        return o - 0.5 + (np.asarray(norm, dtype=np.float64) + 0.5) * self.side


def resize_crop(crop: np.ndarray, size: int, flip: bool = False) -> np.ndarray:
    """A crop (S, S, 3) resized to (size, size, 3) (bilinear; area when shrinking
    by more than 2x), mirrored left-right when `flip` (left hands)."""
    S = crop.shape[0]
    interp = cv2.INTER_AREA if S > 2 * size else cv2.INTER_LINEAR
    out = cv2.resize(crop, (size, size), interpolation=interp) if S != size else crop.copy()
    return np.ascontiguousarray(out[:, ::-1]) if flip else out


IMAGENET_MEAN_RGB = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD_RGB = np.array([0.229, 0.224, 0.225], np.float32)


def imagenet_tensor(bgr: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR -> (1, 3, H, W) float32 RGB, ImageNet-normalised."""
    rgb = bgr[..., ::-1].astype(np.float32) / 255.0
    x = (rgb - IMAGENET_MEAN_RGB) / IMAGENET_STD_RGB
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


__all__ = ["CropWindow", "IMAGENET_MEAN_RGB", "IMAGENET_STD_RGB", "imagenet_tensor", "resize_crop"]
