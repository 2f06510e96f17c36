"""Segment-Anything-style promptable segmenter, run through onnxruntime.

Two ONNX files, as the official SAM export (and MobileSAM / EfficientSAM
exports in the same format):

- the image encoder: input an image tensor (1, 3, L, L) float32, SAM's
  preprocessing applied (`sam_preprocess`: resize the long side to L, RGB
  normalised with mean [123.675, 116.28, 103.53] and std [58.395, 57.12,
  57.375] on 0..255 values, zero padding at the bottom/right); output
  `image_embeddings` (1, C, h, w). L is read from the model's input shape
  (1024 for SAM; `SamSegmenter(..., input_size=)` when the export has a
  dynamic shape). An encoder whose input is (H, W, 3) (exports that fold the
  preprocessing in) gets the raw RGB image as float32.
- the prompt decoder, inputs (float32) `image_embeddings`, `point_coords`
  (1, N, 2) in the resized L-frame, `point_labels` (1, N) (1 positive, 0
  negative, 2 / 3 the box's top-left / bottom-right corners, -1 padding),
  `mask_input` (1, 1, m, m), `has_mask_input` (1,), `orig_im_size` (2,) = [H,
  W]; outputs `masks` (1, K, H, W) logits (threshold at 0), `iou_predictions`
  (1, K), `low_res_masks` (1, K, m, m).

`encode_prompts` builds the decoder's point arrays exactly as SAM's own ONNX
example does. The built-in segmenter (`egopressure.init.training.nets`) follows the
same interface with a small L.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

SAM_PIXEL_MEAN = np.array([123.675, 116.28, 103.53], np.float32)
"""SAM's RGB pixel mean (0..255)."""
SAM_PIXEL_STD = np.array([58.395, 57.12, 57.375], np.float32)
"""SAM's RGB pixel std (0..255)."""


def preprocess_shape(h: int, w: int, long_side: int) -> tuple[int, int]:
    """(new_h, new_w) with the long side resized to `long_side` (SAM's ResizeLongestSide)."""
    scale = long_side / max(h, w)
    return int(h * scale + 0.5), int(w * scale + 0.5)


def apply_coords(coords: np.ndarray, orig_hw: tuple[int, int], long_side: int) -> np.ndarray:
    """Image pixel coordinates (..., 2) (x, y) -> the resized L-frame (SAM's apply_coords)."""
    h, w = orig_hw
    nh, nw = preprocess_shape(h, w, long_side)
    out = np.array(coords, dtype=np.float64, copy=True)
    out[..., 0] *= nw / w
    out[..., 1] *= nh / h
    return out


def sam_preprocess(rgb: np.ndarray, long_side: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (1, 3, L, L) float32: resized, normalised, zero-padded."""
    h, w = rgb.shape[:2]
    nh, nw = preprocess_shape(h, w, long_side)
    x = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    x = (x - SAM_PIXEL_MEAN) / SAM_PIXEL_STD
    out = np.zeros((long_side, long_side, 3), np.float32)
    out[:nh, :nw] = x
    return np.ascontiguousarray(out.transpose(2, 0, 1)[None])


def encode_prompts(orig_hw: tuple[int, int], long_side: int, box: np.ndarray | None = None,
                   points: np.ndarray | None = None, labels: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """SAM decoder prompt arrays: (point_coords (1, N, 2) float32 in the L-frame,
    point_labels (1, N) float32).

    `points` (P, 2) image pixels with `labels` (P,) (1 positive, 0 negative)
    come first; then the box (4,) x0, y0, x1, y1 as two corners labelled 2 and
    3; without a box a padding point (0, 0) labelled -1 is appended (as SAM's
    ONNX example does)."""
    pts = np.zeros((0, 2)) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 2)
    lab = np.zeros(0) if labels is None else np.asarray(labels, dtype=np.float64).reshape(-1)
    if len(pts) != len(lab):
        raise ValueError(f"prompt points ({len(pts)}) and labels ({len(lab)}) differ in number")
    if box is not None:
        b = np.asarray(box, dtype=np.float64).reshape(-1)
        if b.shape != (4,) or not np.all(np.isfinite(b)):
            raise ValueError(f"prompt box must be 4 finite numbers (x0, y0, x1, y1), got {box}")
        pts = np.concatenate([pts, b.reshape(2, 2)])
        lab = np.concatenate([lab, [2.0, 3.0]])
    else:
        pts = np.concatenate([pts, np.zeros((1, 2))])
        lab = np.concatenate([lab, [-1.0]])
    coords = apply_coords(pts, orig_hw, long_side)
    return coords[None].astype(np.float32), lab[None].astype(np.float32)


def ort_session(path: str | Path, threads: int = 1):
    """An onnxruntime CPU session of the model at `path` (error names the file)."""
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: ONNX model not found")
    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ValueError(f"{p}: cannot load ONNX model ({exc})") from None


@dataclass
class MaskResult:
    """A segmenter's answer for one prompt: `mask` (H, W) bool in the image
    given, `score` the predicted IoU, `logits` (H, W) float32."""

    mask: np.ndarray
    score: float
    logits: np.ndarray


class SamSegmenter:
    """SAM-format encoder + decoder ONNX pair (see the module docstring)."""

    def __init__(self, encoder: str | Path, decoder: str | Path, input_size: int | None = None, threads: int = 1):
        self.encoder_path, self.decoder_path = Path(encoder), Path(decoder)
        self.enc = ort_session(encoder, threads)
        self.dec = ort_session(decoder, threads)
        inp = self.enc.get_inputs()[0]
        self._enc_input = inp.name
        self._raw_input = len(inp.shape) == 3
        shape_l = inp.shape[-1] if not self._raw_input else None
        if input_size is None:
            input_size = shape_l if isinstance(shape_l, int) else 1024
        self.input_size = int(input_size)
        names = {i.name: i for i in self.dec.get_inputs()}
        need = ("image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input", "orig_im_size")
        missing = [n for n in need if n not in names]
        if missing:
            raise ValueError(f"{self.decoder_path}: not a SAM-format decoder, inputs {sorted(names)} lack {missing}")
        ms = names["mask_input"].shape
        self.mask_input_size = int(ms[-1]) if isinstance(ms[-1], int) else self.input_size // 4
        self._outputs = [o.name for o in self.dec.get_outputs()]

    def embed(self, bgr: np.ndarray) -> np.ndarray:
        """Image embedding of an (H, W, 3) uint8 BGR image."""
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        x = rgb.astype(np.float32) if self._raw_input else sam_preprocess(rgb, self.input_size)
        return self.enc.run(None, {self._enc_input: x})[0]

    def decode(self, embedding: np.ndarray, orig_hw: tuple[int, int], box: np.ndarray | None = None,
               points: np.ndarray | None = None, labels: np.ndarray | None = None) -> MaskResult:
        """Mask for one prompt (box and/or points in the embedded image's pixels)."""
        coords, labs = encode_prompts(orig_hw, self.input_size, box, points, labels)
        m = self.mask_input_size
        feeds = {
            "image_embeddings": embedding.astype(np.float32),
            "point_coords": coords,
            "point_labels": labs,
            "mask_input": np.zeros((1, 1, m, m), np.float32),
            "has_mask_input": np.zeros(1, np.float32),
            "orig_im_size": np.array(orig_hw, np.float32),
        }
        out = dict(zip(self._outputs, self.dec.run(None, feeds)))
        masks, iou = out["masks"], out["iou_predictions"]
        k = int(np.argmax(iou[0])) if masks.shape[1] > 1 else 0
        logits = masks[0, k].astype(np.float32)
        return MaskResult(logits > 0.0, float(iou[0, k]), logits)

    def segment(self, bgr: np.ndarray, box: np.ndarray | None = None, points: np.ndarray | None = None,
                labels: np.ndarray | None = None) -> MaskResult:
        """Encode `bgr` and decode one prompt."""
        return self.decode(self.embed(bgr), bgr.shape[:2], box, points, labels)


__all__ = [
    "MaskResult", "SAM_PIXEL_MEAN", "SAM_PIXEL_STD", "SamSegmenter", "apply_coords", "encode_prompts",
    "ort_session", "preprocess_shape", "sam_preprocess",
]
