"""Checkpoints: plain `torch.save` of state dicts plus metadata, written
atomically, and non-strict loading of a user's pretrained weights.

A checkpoint file holds a dict:
    format (int), model (state dict), optimizer (state dict or None),
    step (optimizer steps done), epoch (epochs completed), extra (dict, e.g.
    the resolved config or the position inside an epoch), rng (torch CPU/CUDA,
    numpy and Python RNG states, or None), model_class, torch_version.
"""

from __future__ import annotations

import os
import random
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

CHECKPOINT_FORMAT = 1
_STEP_FILE = re.compile(r"^step-(\d+)\.pt$")


def capture_rng_state() -> dict[str, Any]:
    """The global RNG states: torch CPU, every CUDA device, numpy, Python."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": _to_lists(random.getstate()),
    }


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of `capture_rng_state` (CUDA states only where devices exist)."""
    torch.set_rng_state(state["torch"].cpu())
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]][: torch.cuda.device_count()])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    random.setstate(_to_tuples(state["python"]))


def _to_lists(x):
    return [_to_lists(v) for v in x] if isinstance(x, (list, tuple)) else x


def _to_tuples(x):
    return tuple(_to_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


def _unwrap(model: nn.Module) -> nn.Module:
    return getattr(model, "module", model)


def save_checkpoint(path: str | os.PathLike, model: nn.Module, optimizer: torch.optim.Optimizer | None = None,
                    step: int = 0, epoch: int = 0, extra: dict[str, Any] | None = None, *,
                    rng: bool = True) -> Path:
    """Write a checkpoint atomically (a temporary file in the same folder,
    fsync, then `os.replace`): a killed run leaves the previous file intact.

    Args:
        path: destination file (folders are created).
        model: its `state_dict()` is saved (DataParallel/DDP unwrapped).
        optimizer: its `state_dict()`, or None.
        step: optimizer steps done.
        epoch: epochs completed.
        extra: JSON-like metadata (numbers, strings, lists, dicts, tensors).
        rng: also save the global RNG states (for an exact resume).

    Returns:
        the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": _unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "step": int(step),
        "epoch": int(epoch),
        "extra": dict(extra or {}),
        "rng": capture_rng_state() if rng else None,
        "model_class": f"{type(_unwrap(model)).__module__}.{type(_unwrap(model)).__qualname__}",
        "torch_version": str(torch.__version__),
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


@dataclass(frozen=True)
class Checkpoint:
    """What `load_checkpoint` read (the state dicts are applied, not kept)."""

    path: Path
    step: int
    epoch: int
    extra: dict[str, Any]
    rng: dict[str, Any] | None
    model_class: str


def load_checkpoint(path: str | os.PathLike, model: nn.Module | None = None,
                    optimizer: torch.optim.Optimizer | None = None, *, map_location: Any = "cpu",
                    strict: bool = True, restore_rng: bool = False) -> Checkpoint:
    """Read a checkpoint written by `save_checkpoint` and apply it.

    Args:
        path: the file.
        model: loads the model state dict into it (`strict` as given).
        optimizer: loads the optimizer state (moved to the parameters' device).
        map_location: where tensors are loaded first.
        restore_rng: also restore the global RNG states.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    data = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT or "model" not in data:
        raise ValueError(f"checkpoint {path}: not a format-{CHECKPOINT_FORMAT} checkpoint of save_checkpoint")
    if model is not None:
        _unwrap(model).load_state_dict(data["model"], strict=strict)
    if optimizer is not None:
        if data["optimizer"] is None:
            raise ValueError(f"checkpoint {path}: holds no optimizer state")
        optimizer.load_state_dict(data["optimizer"])
    if restore_rng:
        if data["rng"] is None:
            raise ValueError(f"checkpoint {path}: holds no RNG state")
        restore_rng_state(data["rng"])
    return Checkpoint(path, data["step"], data["epoch"], data["extra"], data["rng"], data.get("model_class", ""))


def step_checkpoint_path(checkpoint_dir: str | os.PathLike, step: int) -> Path:
    """checkpoint_dir/step-000001234.pt"""
    return Path(checkpoint_dir) / f"step-{int(step):09d}.pt"


def list_checkpoints(checkpoint_dir: str | os.PathLike) -> list[Path]:
    """The step checkpoints of a folder, oldest first (by step)."""
    d = Path(checkpoint_dir)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _STEP_FILE.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(checkpoint_dir: str | os.PathLike) -> Path | None:
    """The step checkpoint with the highest step, or None."""
    found = list_checkpoints(checkpoint_dir)
    return found[-1] if found else None


@dataclass
class WeightsReport:
    """What `load_pretrained_weights` did.

    Fields:
        path: the weights file.
        loaded: model keys that received a tensor.
        missing: model keys the file did not provide (left as initialised).
        unexpected: file keys (after prefix handling) the model does not have.
        shape_mismatch: (key, file shape, model shape) pairs skipped.
    """

    path: str
    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    shape_mismatch: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)

    def summary(self) -> str:
        def head(keys):
            return ", ".join(list(map(str, keys))[:5]) + (" ..." if len(keys) > 5 else "")
        return (f"weights {self.path}: {len(self.loaded)} tensors loaded, {len(self.missing)} missing "
                f"[{head(self.missing)}], {len(self.unexpected)} unexpected [{head(self.unexpected)}], "
                f"{len(self.shape_mismatch)} shape mismatches [{head([k for k, _, _ in self.shape_mismatch])}]")


def _extract_state_dict(data: Any, path: Path) -> dict[str, torch.Tensor]:
    if isinstance(data, dict):
        for key in ("model", "state_dict", "model_state_dict"):
            if key in data and isinstance(data[key], dict):
                data = data[key]
                break
    if not isinstance(data, dict) or not all(isinstance(v, torch.Tensor) for v in data.values()):
        raise ValueError(f"weights {path}: no state dict of tensors found (looked at keys model, state_dict, "
                         f"model_state_dict and the top level)")
    return data


def load_pretrained_weights(model: nn.Module, path: str | os.PathLike, *, prefix: str = "",
                            strip_prefixes: tuple[str, ...] = ("module.",), trusted: bool = False,
                            map_location: Any = "cpu") -> WeightsReport:
    """Load a user's weights non-strictly (strict=False), skipping tensors whose
    shape differs, and report missing / unexpected / mismatched keys.

    Args:
        model: the module to initialise.
        path: a state dict, a `save_checkpoint` file, or a checkpoint with the
            state dict under "state_dict" (Lightning, e.g. HaMeR) or
            "model_state_dict".
        prefix: keep only keys starting with it and strip it ("backbone." to
            take HaMeR's ViT out of its full checkpoint); "" = all keys.
        strip_prefixes: wrappers removed first ("module." of DataParallel).
        trusted: allow full unpickling (`weights_only=False`) for files that
            carry Python objects; only for files you trust.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights {path}: no such file")
    try:
        data = torch.load(path, map_location=map_location, weights_only=not trusted)
    except Exception as e:  # noqa: BLE001 - re-raised with the file named
        if trusted:
            raise
        raise ValueError(f"weights {path}: could not be read with weights_only=True ({e}); "
                         f"pass trusted=True for a file you trust") from e
    state = _extract_state_dict(data, path)
    cleaned: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        for sp in strip_prefixes:
            if key.startswith(sp):
                key = key[len(sp):]
        if prefix:
            if not key.startswith(prefix):
                continue
            key = key[len(prefix):]
        cleaned[key] = value
    target = _unwrap(model)
    own = target.state_dict()
    report = WeightsReport(str(path))
    loadable = {}
    for key, value in cleaned.items():
        if key not in own:
            report.unexpected.append(key)
        elif tuple(own[key].shape) != tuple(value.shape):
            report.shape_mismatch.append((key, tuple(value.shape), tuple(own[key].shape)))
        else:
            loadable[key] = value
    result = target.load_state_dict(loadable, strict=False)
    report.loaded = sorted(loadable)
    mismatched = {k for k, _, _ in report.shape_mismatch}
    report.missing = sorted(set(result.missing_keys) - mismatched)
    report.unexpected += list(result.unexpected_keys)
    return report
