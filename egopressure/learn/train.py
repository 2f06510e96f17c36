"""Library-level training loop for the pressure models (no MLflow, no Prefect:
losses and metrics go to an `egopressure.progress.Progress`).

- `fit(...)`: Adam with the PressureVision schedule (lr 1e-3, then 1e-4 after
  `lr_drop_step` optimizer steps), per-step losses (`train/loss`, `train/<part>`,
  `train/lr`), validation per epoch (`val/loss`, `val/<metric>`), checkpoints
  every N steps and at each epoch end, written atomically, and an exact resume
  from the latest checkpoint in `checkpoint_dir` (model, optimizer, step,
  epoch, position in the epoch, RNG state).
- `evaluate(model, loader, metrics, predict_fn)`: accumulate pressure metrics.

Batches are whatever the loader yields (dicts of tensors for the provided
`loss_fn`/`predict_fn`s: see `pressure_vision_loss`, `PressureFormerLoss`);
tensors are moved to the device. The device is the GPU when present, else the
CPU, from the same code.

Reproducibility: at the start of every epoch `fit` seeds torch, numpy and
Python's `random` with f(seed, epoch), so an epoch's sample order and
augmentation draws depend only on (seed, epoch). A resume inside an epoch
re-creates that epoch's iterator, skips the batches already trained on (they
are loaded and dropped) and then restores the RNG state saved with the
checkpoint, so a killed run continues bit-for-bit where it stopped
(deterministic kernels assumed: CPU, or `deterministic=True`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Mapping

import numpy as np
import torch
from torch import Tensor, nn

from egopressure.configbase import ConfigBase
from egopressure.learn.metrics import PressureMetrics
from egopressure.learn.models.checkpoint import (
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
    step_checkpoint_path,
)
from egopressure.learn.models.pressure_vision_net import pressure_vision_predict
from egopressure.progress import NULL_PROGRESS, Progress

LossFn = Callable[[nn.Module, Any], "Tensor | tuple[Tensor, Mapping[str, Tensor | float]]"]
"""(model, batch) -> loss, or (loss, {part name: value}) for per-part logging."""

PredictFn = Callable[[nn.Module, Any], Any]
"""(model, batch) -> (pred_kpa, gt_kpa, valid or None), or a mapping
{metrics name: (pred_kpa, gt_kpa, valid)} when `metrics` is a mapping."""


class TrainConfig(ConfigBase):
    """Optimisation and checkpointing of `fit` (defaults: PressureVision /
    EgoPressure's schedule)."""

    epochs: int = 1
    """Passes over the training loader."""

    max_steps: int | None = None
    """Stop after this many optimizer steps in total (the paper: 600k); None =
    run all epochs."""

    lr: float = 1e-3
    """Adam learning rate before `lr_drop_step`."""

    lr_after: float = 1e-4
    """Adam learning rate from `lr_drop_step` on."""

    lr_drop_step: int = 100_000
    """Optimizer step at which lr becomes `lr_after` (the paper: 100k)."""

    adam_betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas."""

    weight_decay: float = 0.0
    """Adam (L2) weight decay."""

    grad_clip_norm: float | None = None
    """Clip the global gradient norm to this; None = no clipping."""

    checkpoint_every_steps: int = 1000
    """Write a checkpoint every N optimizer steps (and at each epoch end)."""

    keep_checkpoints: int | None = 3
    """Keep the newest N checkpoint files; None = keep all."""

    validate_every_epochs: int = 1
    """Run validation after every N-th epoch (when a val loader is given)."""

    log_every_steps: int = 1
    """Report train/loss every N steps."""

    seed: int = 0
    """Base seed of the per-epoch seeding (see the module docstring)."""

    device: Literal["auto", "cpu", "cuda"] = "auto"
    """"auto": CUDA when available, else CPU."""

    deterministic: bool = False
    """torch.use_deterministic_algorithms(True) (warn-only) for exact GPU resumes."""


@dataclass
class FitResult:
    """What `fit` ended with.

    Fields:
        step: optimizer steps done in total.
        epoch: epochs completed.
        last_checkpoint: the last checkpoint written (or resumed from).
        resumed_from: the checkpoint the run resumed from, or None.
        val_metrics: the last validation's values ({} if none ran).
        last_train_loss: the last step's loss (NaN if no step ran).
    """

    step: int
    epoch: int
    last_checkpoint: Path | None
    resumed_from: Path | None
    val_metrics: dict[str, float] = field(default_factory=dict)
    last_train_loss: float = math.nan


def resolve_device(device: str = "auto") -> torch.device:
    """"auto" -> cuda if available else cpu."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor of a (nested dict/list/tuple) batch to `device`."""
    if isinstance(batch, Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(to_device(v, device) for v in batch)
    return batch


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """Learning rate for the optimizer step after `step` steps are done."""
    return cfg.lr if step < cfg.lr_drop_step else cfg.lr_after


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """Adam over the trainable parameters."""
    params = [p for p in model.parameters() if p.requires_grad]
    return torch.optim.Adam(params, lr=cfg.lr, betas=tuple(cfg.adam_betas), weight_decay=cfg.weight_decay)


def seed_epoch(seed: int, epoch: int) -> None:
    """Seed torch (CPU and CUDA), numpy and `random` from (seed, epoch)."""
    s = (int(seed) * 1_000_003 + int(epoch)) % (2 ** 32)
    torch.manual_seed(s)
    np.random.seed(s)
    import random

    random.seed(s)


def _unpack_loss(out) -> tuple[Tensor, dict[str, float]]:
    if isinstance(out, tuple):
        loss, parts = out
    else:
        loss, parts = out, {}
    return loss, {k: float(v.detach()) if isinstance(v, Tensor) else float(v) for k, v in parts.items()}


def _batches_per_epoch(loader: Iterable) -> int | None:
    try:
        return len(loader)  # type: ignore[arg-type]
    except TypeError:
        return None


@torch.no_grad()
def evaluate(model: nn.Module, loader: Iterable, metrics, predict_fn: PredictFn = pressure_vision_predict,
             device: torch.device | str | None = None) -> dict[str, float]:
    """Accumulate pressure metrics over a loader (the model in eval mode).

    Args:
        model: the model.
        loader: yields batches.
        metrics: an accumulator (`PressureMetrics`, `UVPressureMetrics`) or a
            mapping {name: accumulator}; each is reset first.
        predict_fn: (model, batch) -> (pred_kpa, gt_kpa, valid) (a mapping of
            such triples when `metrics` is a mapping); the default is
            PressureVisionNet's (argmax force-class pressure vs "pressure").
        device: where to run; default the model's device.

    Returns:
        the metrics' `compute()` ({name}/{key} for a mapping).
    """
    device = torch.device(device) if device is not None else next(model.parameters()).device
    accumulators = metrics if isinstance(metrics, Mapping) else {"": metrics}
    for m in accumulators.values():
        m.reset()
    was_training = model.training
    model.eval()
    try:
        for batch in loader:
            out = predict_fn(model, to_device(batch, device))
            triples = out if isinstance(out, Mapping) else {"": out}
            if triples.keys() != accumulators.keys():
                raise ValueError(f"predict_fn returned {sorted(triples)} but metrics are {sorted(accumulators)}")
            for name, (pred, gt, valid) in triples.items():
                accumulators[name].update(pred, gt, valid)
    finally:
        model.train(was_training)
    result: dict[str, float] = {}
    for name, m in accumulators.items():
        for k, v in m.compute().items():
            result[f"{name}/{k}" if name else k] = v
    return result


@torch.no_grad()
def validation_loss(model: nn.Module, loader: Iterable, loss_fn: LossFn, device: torch.device) -> float:
    """Mean of `loss_fn` over the loader's batches (eval mode)."""
    was_training = model.training
    model.eval()
    total, n = 0.0, 0
    try:
        for batch in loader:
            loss, _ = _unpack_loss(loss_fn(model, to_device(batch, device)))
            total += float(loss)
            n += 1
    finally:
        model.train(was_training)
    return total / n if n else math.nan


def fit(model: nn.Module, train_loader: Iterable, val_loader: Iterable | None, loss_fn: LossFn,
        cfg: TrainConfig | None = None, checkpoint_dir: str | os.PathLike | None = None,
        progress: Progress = NULL_PROGRESS, resume: bool = True, *,
        predict_fn: PredictFn | None = None,
        make_metrics: Callable[[], Any] | None = PressureMetrics) -> FitResult:
    """Train `model`.

    Args:
        model: the module (moved to the device).
        train_loader: re-iterable, yields training batches (e.g. a DataLoader).
        val_loader: validation batches, or None.
        loss_fn: (model, batch) -> loss or (loss, parts), see `LossFn`.
        cfg: optimisation/checkpoint settings (`TrainConfig()` by default).
        checkpoint_dir: folder of step-<step>.pt checkpoints (None = no
            checkpoints, no resume).
        progress: receives train/loss per step, val metrics per epoch,
            checkpoint artifacts and messages.
        resume: continue from the latest checkpoint of `checkpoint_dir`.
        predict_fn: for validation metrics (see `evaluate`); None = only
            val/loss.
        make_metrics: () -> a fresh metrics accumulator (or mapping) per
            validation.

    Returns:
        `FitResult`.
    """
    cfg = cfg or TrainConfig()
    if cfg.checkpoint_every_steps < 1 or cfg.log_every_steps < 1 or cfg.validate_every_epochs < 1:
        raise ValueError("TrainConfig: checkpoint_every_steps, log_every_steps and validate_every_epochs must be >= 1")
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    device = resolve_device(cfg.device)
    model.to(device)
    optimizer = make_optimizer(model, cfg)
    ckpt_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None

    step, epoch, step_in_epoch = 0, 0, 0
    rng_to_restore = None
    resumed_from = last_ckpt = None
    val_metrics: dict[str, float] = {}
    if resume and ckpt_dir is not None and (found := latest_checkpoint(ckpt_dir)) is not None:
        c = load_checkpoint(found, model, optimizer, map_location=device)
        step, epoch = c.step, c.epoch
        step_in_epoch = int(c.extra.get("step_in_epoch", 0))
        val_metrics = dict(c.extra.get("val_metrics", {}))
        rng_to_restore = c.rng if step_in_epoch > 0 else None
        resumed_from = last_ckpt = found
        progress.message(f"resumed from {found}: step {step}, epoch {epoch}, {step_in_epoch} batches into it")

    per_epoch = _batches_per_epoch(train_loader)
    total = cfg.epochs * per_epoch if per_epoch is not None else None
    if total is not None and cfg.max_steps is not None:
        total = min(total, cfg.max_steps)
    extra_base: dict[str, Any] = {"train_config": cfg.model_dump(mode="json")}
    model_cfg = getattr(model, "cfg", None)
    if isinstance(model_cfg, ConfigBase):
        extra_base["model_config"] = model_cfg.model_dump(mode="json")

    saved_step = step if resumed_from is not None else -1

    def save(at_epoch: int, in_epoch: int) -> None:
        nonlocal last_ckpt, saved_step
        if ckpt_dir is None:
            return
        progress.flush()  # the history reaches this step before the checkpoint that claims it exists
        path = save_checkpoint(step_checkpoint_path(ckpt_dir, step), model, optimizer, step, at_epoch,
                               {**extra_base, "step_in_epoch": in_epoch, "val_metrics": val_metrics})
        if cfg.keep_checkpoints is not None:
            for old in list_checkpoints(ckpt_dir)[: -cfg.keep_checkpoints]:
                old.unlink(missing_ok=True)
        progress.artifact(str(path), "checkpoint")
        last_ckpt, saved_step = path, step

    def done() -> bool:
        return cfg.max_steps is not None and step >= cfg.max_steps

    last_loss = math.nan
    model.train()
    while epoch < cfg.epochs and not done():
        seed_epoch(cfg.seed, epoch)
        batches = iter(train_loader)
        try:
            for _ in range(step_in_epoch):  # fast-forward to where the checkpoint was taken
                next(batches)
        except StopIteration:
            progress.message(f"resume: the loader has fewer than {step_in_epoch} batches; epoch {epoch} ends")
        if rng_to_restore is not None:
            restore_rng_state(rng_to_restore)
            rng_to_restore = None
        finished_epoch = True
        while True:
            if done():  # checked before fetching, so no batch is drawn in vain
                finished_epoch = per_epoch is not None and step_in_epoch >= per_epoch
                break
            try:
                batch = next(batches)
            except StopIteration:
                break
            lr = learning_rate(cfg, step)
            for group in optimizer.param_groups:
                group["lr"] = lr
            optimizer.zero_grad(set_to_none=True)
            loss, parts = _unpack_loss(loss_fn(model, to_device(batch, device)))
            if not torch.isfinite(loss.detach()):
                raise FloatingPointError(f"fit: non-finite loss {float(loss.detach())} at step {step + 1} (epoch {epoch})")
            loss.backward()
            if cfg.grad_clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm)
            optimizer.step()
            step += 1
            step_in_epoch += 1
            last_loss = float(loss.detach())
            if step % cfg.log_every_steps == 0:
                progress.metric("train/loss", last_loss, step)
                for name, value in parts.items():
                    progress.metric(f"train/{name}", value, step)
                progress.metric("train/lr", lr, step)
            if total is not None:
                progress.advance("train steps", step, total)
            if step % cfg.checkpoint_every_steps == 0:
                save(epoch, step_in_epoch)
        if not finished_epoch:
            break
        epoch += 1
        step_in_epoch = 0
        if val_loader is not None and epoch % cfg.validate_every_epochs == 0:
            val_metrics = {"loss": validation_loss(model, val_loader, loss_fn, device)}
            if predict_fn is not None and make_metrics is not None:
                val_metrics.update(evaluate(model, val_loader, make_metrics(), predict_fn, device))
            for name, value in val_metrics.items():
                progress.metric(f"val/{name}", value, step)
        save(epoch, 0)
        progress.message(f"epoch {epoch} done at step {step}")

    if saved_step != step:  # stopped by max_steps between checkpoints
        save(epoch, step_in_epoch)
    return FitResult(step, epoch, last_ckpt, resumed_from, val_metrics, last_loss)
