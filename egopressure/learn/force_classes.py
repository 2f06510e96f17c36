"""Force classes: the quantized pressure that PressureVisionNet and
PressureFormer predict (PressureVision's 9 classes).

A pressure value p (kPa) falls in class i where p >= FORCE_CLASS_EDGES_KPA[i]
(the largest such i); values below 0 (noise) are class 0. Each class maps back
to one representative pressure: 0 for class 0, the midpoint of its edges for
classes 1..7, and 64 + 32 / 2 = 80 kPa for the open-ended last class.

Every function takes numpy arrays or torch tensors (any shape) and returns the
same kind, on the same device.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import Tensor

FORCE_CLASS_EDGES_KPA: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
"""Lower edge of each force class, kPa; class i where pressure >= edge i."""

FORCE_CLASS_PRESSURE_KPA: tuple[float, ...] = (0.0, 0.75, 1.5, 3.0, 6.0, 12.0, 24.0, 48.0, 80.0)
"""Representative pressure of each force class, kPa (class -> pressure)."""

NUM_FORCE_CLASSES: int = len(FORCE_CLASS_EDGES_KPA)
"""C = 9 force classes."""


def pressure_to_class(pressure_kpa):
    """Force class of each pressure value.

    Args:
        pressure_kpa: (...) pressure, kPa (numpy array or torch tensor). NaN is
            rejected.

    Returns:
        (...) int64 class index in [0, 9): the largest i with
        pressure >= FORCE_CLASS_EDGES_KPA[i]; negative pressure -> 0.
    """
    if isinstance(pressure_kpa, Tensor):
        if torch.isnan(pressure_kpa).any():
            raise ValueError("pressure_to_class: pressure_kpa contains NaN")
        edges = torch.tensor(FORCE_CLASS_EDGES_KPA, dtype=pressure_kpa.dtype if pressure_kpa.is_floating_point()
                             else torch.float32, device=pressure_kpa.device)
        p = pressure_kpa.to(edges.dtype).contiguous()
        cls = torch.bucketize(p, edges, right=True) - 1
        return cls.clamp_(min=0).to(torch.int64)
    p = np.asarray(pressure_kpa, dtype=np.float64)
    if np.isnan(p).any():
        raise ValueError("pressure_to_class: pressure_kpa contains NaN")
    cls = np.searchsorted(np.asarray(FORCE_CLASS_EDGES_KPA), p, side="right") - 1
    return np.maximum(cls, 0).astype(np.int64)


def class_to_pressure(force_class):
    """Representative pressure of each force class.

    Args:
        force_class: (...) integer class index in [0, 9) (numpy or torch).

    Returns:
        (...) float32 pressure, kPa (FORCE_CLASS_PRESSURE_KPA[class]).
    """
    if isinstance(force_class, Tensor):
        if force_class.is_floating_point():
            raise TypeError("class_to_pressure: force_class must be an integer tensor")
        if force_class.numel() and (force_class.min() < 0 or force_class.max() >= NUM_FORCE_CLASSES):
            raise ValueError(f"class_to_pressure: force_class outside [0, {NUM_FORCE_CLASSES})")
        table = torch.tensor(FORCE_CLASS_PRESSURE_KPA, dtype=torch.float32, device=force_class.device)
        return table[force_class.long()]
    c = np.asarray(force_class)
    if not np.issubdtype(c.dtype, np.integer):
        raise TypeError("class_to_pressure: force_class must be an integer array")
    if c.size and (c.min() < 0 or c.max() >= NUM_FORCE_CLASSES):
        raise ValueError(f"class_to_pressure: force_class outside [0, {NUM_FORCE_CLASSES})")
    return np.asarray(FORCE_CLASS_PRESSURE_KPA, dtype=np.float32)[c]


def logits_to_pressure(logits, dim: int = 1, mode: Literal["argmax", "expected"] = "argmax"):
    """Pressure from force-class logits.

    Args:
        logits: (B, C, H, W) (or any shape with C = 9 along `dim`) force-class
            logits, numpy or torch.
        dim: the class axis.
        mode: "argmax" -> pressure of the most likely class (PressureVision's
            evaluation); "expected" -> softmax-weighted mean of the class
            pressures, sum_i softmax(logits)_i * FORCE_CLASS_PRESSURE_KPA[i]
            (differentiable in the logits).

    Returns:
        logits' shape without `dim`, float32 pressure in kPa.
    """
    is_numpy = not isinstance(logits, Tensor)
    x = torch.from_numpy(np.asarray(logits)) if is_numpy else logits
    if x.shape[dim] != NUM_FORCE_CLASSES:
        raise ValueError(f"logits_to_pressure: logits has {x.shape[dim]} classes along dim {dim}, "
                         f"expected {NUM_FORCE_CLASSES}")
    if mode == "argmax":
        out = class_to_pressure(x.argmax(dim=dim))
    elif mode == "expected":
        table = torch.tensor(FORCE_CLASS_PRESSURE_KPA, dtype=x.dtype if x.is_floating_point() else torch.float32,
                             device=x.device)
        shape = [1] * x.dim()
        shape[dim] = NUM_FORCE_CLASSES
        out = (torch.softmax(x.to(table.dtype), dim=dim) * table.view(shape)).sum(dim=dim)
    else:
        raise ValueError(f"logits_to_pressure: mode must be 'argmax' or 'expected', got {mode!r}")
    return out.detach().cpu().numpy().astype(np.float32) if is_numpy else out
