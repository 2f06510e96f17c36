"""One benchmark experiment: a model, the datasets over annotated stores, its
loss, training (`egopressure.learn.train.fit`) and the evaluation table.

`ExperimentConfig` says everything the result depends on (model, data, split,
optimisation, loss weights, evaluation); `run_training(cfg, sequences,
work_dir)` trains with checkpoints in `work_dir/checkpoints/` (resuming from
the latest), evaluates the final model on the test participants and writes
`work_dir/metrics.json`; `run_evaluation(checkpoint, cfg, sequences)`
evaluates a checkpoint. Both report through a `Progress` (no MLflow here).

Models and how they are fed (`MODEL_KINDS`):

- "pressure_vision_net": RGB crops (`data.keypoints` = "none"), cross-entropy
  on the force classes of the image pressure;
- "pressure_vision_net_keypoints": RGB + the 2.5D keypoint channel
  (`data.keypoints` = "gt" or "predicted");
- "pressure_former": RGB crop + V_hand (`data.mesh`), L_PF = w1 L_c + w2 L_p
  with L_p through the differentiable renderer
  (`egopressure.learn.hand_render`), w1 = 0.2, w2 = 0.05.

Evaluation (`evaluate_experiment`): the image metrics (contact IoU,
volumetric IoU, MAE kPa, temporal accuracy; PressureVision's evaluator,
accumulated over the test set, pixels inside the recorded image) and the UV
metrics (UV contact IoU, UV volumetric IoU over the layout's texels). A
PressureFormer's image pressure is its UV prediction rendered on the far side
of V_hand (argmax of the rendered class probabilities); an image model's UV
pressure is its image prediction baked onto the UV map through the same mesh.
"""

from __future__ import annotations

import functools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field, model_validator
from torch.utils.data import DataLoader, Subset

from egopressure.configbase import ConfigBase, canonical_json, content_hash
from egopressure.learn.datasets import AnnotatedSequence, BenchmarkData, DatasetConfig, SplitConfig, build_datasets, \
    collate
from egopressure.learn.force_classes import class_to_pressure, logits_to_pressure
from egopressure.learn.hand_render import HandPressureRenderer, hand_uv_layout, pressure_former_render_fn
from egopressure.learn.metrics import DEFAULT_CONTACT_THRESHOLD_KPA, PressureMetrics, UVPressureMetrics
from egopressure.learn.models import PressureFormerLoss, build_model, contact_class_weights, latest_checkpoint, \
    load_checkpoint, pressure_vision_loss
from egopressure.learn.train import FitResult, TrainConfig, evaluate, fit
from egopressure.progress import NULL_PROGRESS, Progress

MODEL_KINDS = ("pressure_vision_net", "pressure_vision_net_keypoints", "pressure_former")

CPU_PRESETS: dict[str, dict[str, Any]] = {
    "pressure_vision_net": {"preset": "light", "overrides": {"decoder_pyramid_channels": 64,
                                                             "decoder_segmentation_channels": 32}},
    "pressure_vision_net_keypoints": {"preset": "light", "overrides": {"decoder_pyramid_channels": 64,
                                                                       "decoder_segmentation_channels": 32}},
    "pressure_former": {"preset": "tiny", "overrides": {"backbone_depth": 4, "decoder_dim": 64, "decoder_depth": 1,
                                                        "decoder_heads": 4, "decoder_mlp_dim": 128,
                                                        "uv_feature_dim": 16, "conv_hidden": 16}},
}
"""The CPU presets of the benchmarks: PressureVisionNet = FPN + ResNet-18 with
narrow decoders (the paper: SE-ResNeXt50, preset "paper"); PressureFormer =
a 4-block ViT-Ti/16 and a 1-layer 64-wide decoder (the paper: HaMeR's ViT-H, 6 x 1024)."""


class ModelSpec(ConfigBase):
    """Which model: a registry name, a preset and config overrides."""

    name: Literal["pressure_vision_net", "pressure_vision_net_keypoints", "pressure_former"] = "pressure_vision_net"
    preset: str = "paper"
    """`egopressure.learn.models.PRESETS[name]`: "paper", "light", "mobile" (PVN); "paper", "small", "tiny" (PF)."""
    overrides: dict[str, Any] = Field(default_factory=dict)
    """Model config fields (e.g. {"weights_path": "my.pt"}: a user's checkpoint; never downloaded)."""

    @staticmethod
    def cpu(name: str, **overrides) -> "ModelSpec":
        """The CPU preset of a model (`CPU_PRESETS`)."""
        p = CPU_PRESETS[name]
        return ModelSpec(name=name, preset=p["preset"], overrides={**p["overrides"], **overrides})


class LossConfig(ConfigBase):
    """PressureFormer's loss L_PF = w1 L_c + w2 L_p (paper, supplementary)."""

    w1: float = 0.2
    """Weight of the coarse UV-pressure loss L_c."""
    w2: float = 0.05
    """Weight of the image pressure loss L_p (rendered through the renderer)."""
    use_coarse_uv_loss: bool = True
    """False: the paper's "PressureFormer w/o L_c"."""
    use_pressure_loss: bool = True
    """L_p through the differentiable renderer."""
    contact_class_weight: float = Field(1.0, gt=0)
    """Cross-entropy weight of the force classes above "no pressure", for
    every model (1: the paper's plain cross-entropy). Contact covers ~0.5 % of
    a 64-pixel hand crop: with plain cross-entropy the CPU benchmarks' short
    runs (hundreds of steps) predict no contact at all; they use 10."""


class EvalConfig(ConfigBase):
    """How the test set is evaluated."""

    contact_threshold_kpa: float = DEFAULT_CONTACT_THRESHOLD_KPA
    """Contact where pressure > threshold (PressureVision: 1.0 kPa)."""
    uv_metrics: bool = True
    """Also the UV metrics (image models: their prediction baked onto the UV map)."""
    max_samples: int | None = None
    """Evaluate on at most this many test samples (evenly spaced); None = all."""
    val_max_samples: int | None = 64
    """Validation samples per epoch (evenly spaced); None = all."""
    bake_tol_m: float = 0.004
    """Far-side tolerance of the UV baking, metres."""


class ExperimentConfig(ConfigBase):
    """Everything a benchmark run depends on."""

    model: ModelSpec = Field(default_factory=ModelSpec)
    data: DatasetConfig = Field(default_factory=DatasetConfig)
    split: SplitConfig = Field(default_factory=SplitConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)
    batch_size: int = 8
    """Batch size (paper: 8)."""
    num_workers: int = 0
    """DataLoader worker processes."""

    @model_validator(mode="after")
    def _consistent(self) -> "ExperimentConfig":
        name, kp = self.model.name, self.data.keypoints
        if name == "pressure_vision_net" and kp != "none":
            raise ValueError("model pressure_vision_net takes RGB only: set data.keypoints = 'none'")
        if name == "pressure_vision_net_keypoints" and kp == "none":
            raise ValueError("model pressure_vision_net_keypoints needs the 2.5D channel: data.keypoints = "
                             "'gt' or 'predicted'")
        if name == "pressure_former" and kp != "none":
            raise ValueError("pressure_former takes RGB and V_hand: set data.keypoints = 'none'")
        if name == "pressure_former" and self.data.crop_size % 16:
            raise ValueError("pressure_former: data.crop_size must be a multiple of the ViT patch (16)")
        return self

    def key(self, data_key: str, code_version: str = "") -> str:
        """Content key of a trained model: data + this config + code."""
        return content_hash(canonical_json({"data": data_key, "config": self.model_dump(mode="json"),
                                            "code": code_version}))


def build_experiment_model(cfg: ExperimentConfig, progress: Progress = NULL_PROGRESS) -> torch.nn.Module:
    """The model of `cfg` (weights None by default; `model.overrides.weights_path` loads a user's)."""
    overrides = dict(cfg.model.overrides)
    kw = {}
    if cfg.model.name == "pressure_former":
        overrides.setdefault("backbone_image_size", (cfg.data.crop_size, cfg.data.crop_size))
        kw["uv_layout"] = hand_uv_layout()
    return build_model(cfg.model.name, cfg.model.preset, progress=progress, **kw, **overrides)


def _renderer(cfg: ExperimentConfig) -> HandPressureRenderer:
    s = cfg.data.crop_size
    return HandPressureRenderer(hand_uv_layout(), (s, s), tol_m=cfg.eval.bake_tol_m)


def make_loss_fn(cfg: ExperimentConfig, renderer: HandPressureRenderer | None = None):
    """(model, batch) -> (loss, parts) for `fit`."""
    lc = cfg.loss
    weights = contact_class_weights(lc.contact_class_weight)
    if cfg.model.name != "pressure_former":
        return pressure_vision_loss if weights is None else functools.partial(pressure_vision_loss,
                                                                               class_weights=weights)
    render_fn = None
    if lc.use_pressure_loss:
        render_fn = pressure_former_render_fn(renderer or _renderer(cfg))
    return PressureFormerLoss(w1=lc.w1, w2=lc.w2, use_coarse_uv_loss=lc.use_coarse_uv_loss, render_fn=render_fn,
                              class_weights=weights)


def needs_renderer(cfg: ExperimentConfig) -> bool:
    """PressureFormer (L_p, image prediction) and the UV metrics need the renderer."""
    return cfg.model.name == "pressure_former" or cfg.eval.uv_metrics


def make_predict_fn(cfg: ExperimentConfig, renderer: HandPressureRenderer | None):
    """(model, batch) -> {"image": (pred, gt, valid)[, "uv": (pred, gt, valid texels)]} in kPa."""
    uv = cfg.eval.uv_metrics
    if renderer is None and needs_renderer(cfg):
        raise ValueError("make_predict_fn: this experiment needs a HandPressureRenderer")
    texels = renderer.scatter.valid_texels if renderer is not None else None

    def predict(model, batch):
        if cfg.model.name == "pressure_former":
            out = model(batch["image"][:, :3], batch["vertices"])
            probs = renderer.render_probabilities(out.uv_logits, batch["vertices"], batch["K"])
            result = {"image": (class_to_pressure(probs.argmax(1)), batch["pressure"], batch["valid"])}
            if uv:
                result["uv"] = (logits_to_pressure(out.uv_logits, 1, "argmax"), batch["uv_pressure"],
                                texels.to(out.uv_logits.device))
            return result
        pred = logits_to_pressure(model(batch["image"]), 1, "argmax")
        result = {"image": (pred, batch["pressure"], batch["valid"])}
        if uv:
            baked = renderer.bake_image_pressure(pred, batch["vertices"], batch["K"])
            result["uv"] = (baked, batch["uv_pressure"], texels.to(pred.device))
        return result

    return predict


def make_metrics_fn(cfg: ExperimentConfig):
    thr = cfg.eval.contact_threshold_kpa

    def make():
        m = {"image": PressureMetrics(thr)}
        if cfg.eval.uv_metrics:
            m["uv"] = UVPressureMetrics(thr)
        return m

    return make


def _subset(ds, n: int | None):
    if n is None or len(ds) <= n:
        return ds
    return Subset(ds, np.linspace(0, len(ds) - 1, n).round().astype(int).tolist())


def flatten_metrics(raw: dict[str, float]) -> dict[str, float]:
    """evaluate()'s {"image/contact_iou", "uv/uv_contact_iou", ...} -> flat names
    (contact_iou, volumetric_iou, mae_kpa, temporal_accuracy, uv_contact_iou, uv_volumetric_iou)."""
    out = {}
    for k, v in raw.items():
        name = k.split("/", 1)[-1]
        if k.startswith("uv/") and name not in ("uv_contact_iou", "uv_volumetric_iou"):
            continue
        out[name] = float(v)
    return out


def evaluate_experiment(model: torch.nn.Module, cfg: ExperimentConfig, dataset,
                        renderer: HandPressureRenderer | None = None, device: str | None = None) -> dict[str, float]:
    """The test metrics of `model` on `dataset` (see the module docstring)."""
    if renderer is None and needs_renderer(cfg):
        renderer = _renderer(cfg)
    loader = DataLoader(_subset(dataset, cfg.eval.max_samples), batch_size=cfg.batch_size, shuffle=False,
                        collate_fn=collate, num_workers=cfg.num_workers)
    raw = evaluate(model, loader, make_metrics_fn(cfg)(), make_predict_fn(cfg, renderer), device)
    out = flatten_metrics(raw)
    out["samples"] = float(min(len(dataset), cfg.eval.max_samples or len(dataset)))
    return out


@dataclass
class TrainingResult:
    """What `run_training` produced."""

    fit: FitResult
    test_metrics: dict[str, float]
    checkpoint: Path | None
    data: dict[str, Any]
    seconds: float
    files: dict[str, str] = field(default_factory=dict)


def describe_data(data: BenchmarkData) -> dict[str, Any]:
    """Small JSON summary of the splits (for logs and tables)."""
    return {"key": data.key, "train_participants": list(data.split.train), "val_participants": list(data.split.val),
            "test_participants": list(data.split.test), "train_samples": len(data.train),
            "val_samples": len(data.val) if data.val is not None else 0, "test_samples": len(data.test),
            "annotation_sources": sorted(set(data.annotation_sources.values()))}


def run_training(cfg: ExperimentConfig, sequences: list[AnnotatedSequence], work_dir: str | os.PathLike,
                 progress: Progress = NULL_PROGRESS, resume: bool = True, data: BenchmarkData | None = None
                 ) -> TrainingResult:
    """Train `cfg` on the participant split of `sequences`, checkpointing into
    `work_dir/checkpoints/` (resume from the latest), then evaluate on the
    test participants; writes `work_dir/metrics.json` and
    `work_dir/experiment.json` (the resolved config)."""
    t0 = time.perf_counter()
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    (work / "experiment.json").write_text(json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True) + "\n")
    data = data or build_datasets(sequences, cfg.data, cfg.split)
    info = describe_data(data)
    progress.message(f"data: {info['train_samples']} train / {info['val_samples']} val / {info['test_samples']} "
                     f"test samples; test participants {info['test_participants']}")
    if len(data.train) < cfg.batch_size:
        raise ValueError(f"run_training: {len(data.train)} training samples, fewer than one batch of {cfg.batch_size}")
    torch.manual_seed(cfg.train.seed)
    model = build_experiment_model(cfg, progress)
    renderer = _renderer(cfg) if needs_renderer(cfg) else None
    loss_fn = make_loss_fn(cfg, renderer)
    train_loader = DataLoader(data.train, batch_size=cfg.batch_size, shuffle=True, drop_last=True, collate_fn=collate,
                              num_workers=cfg.num_workers)
    val_loader = None
    if data.val is not None and len(data.val):
        val_loader = DataLoader(_subset(data.val, cfg.eval.val_max_samples), batch_size=cfg.batch_size,
                                shuffle=False, collate_fn=collate, num_workers=cfg.num_workers)
    result = fit(model, train_loader, val_loader, loss_fn, cfg.train, work / "checkpoints", progress, resume,
                 predict_fn=make_predict_fn(cfg, renderer), make_metrics=make_metrics_fn(cfg))
    test = evaluate_experiment(model, cfg, data.test, renderer)
    for k, v in test.items():
        progress.metric(f"test/{k}", v, result.step)
    out = {"test": test, "val": result.val_metrics, "data": info, "step": result.step, "epoch": result.epoch,
           "checkpoint": str(result.last_checkpoint) if result.last_checkpoint else None}
    (work / "metrics.json").write_text(json.dumps(out, indent=2, sort_keys=True, default=float) + "\n")
    data.train.close()
    data.test.close()
    if data.val is not None:
        data.val.close()
    return TrainingResult(result, test, result.last_checkpoint, info, time.perf_counter() - t0,
                          {"metrics": str(work / "metrics.json"), "experiment": str(work / "experiment.json")})


def load_experiment_checkpoint(path: str | os.PathLike, cfg: ExperimentConfig) -> torch.nn.Module:
    """A model of `cfg` with a `fit` checkpoint's weights."""
    model = build_experiment_model(cfg)
    load_checkpoint(path, model)
    return model


def run_evaluation(checkpoint: str | os.PathLike, cfg: ExperimentConfig, sequences: list[AnnotatedSequence],
                   progress: Progress = NULL_PROGRESS) -> dict[str, float]:
    """Evaluate a checkpoint (a file, or a folder: its latest step checkpoint)
    on the test participants of `sequences`."""
    path = Path(checkpoint)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise FileNotFoundError(f"{path}: no step checkpoints")
        path = found
    model = load_experiment_checkpoint(path, cfg)
    data = build_datasets(sequences, cfg.data, cfg.split)
    metrics = evaluate_experiment(model, cfg, data.test)
    for k, v in metrics.items():
        progress.metric(f"test/{k}", v)
    return metrics


def format_percent(v: float) -> str:
    return "  n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:5.1f}"


__all__ = ["CPU_PRESETS", "EvalConfig", "ExperimentConfig", "LossConfig", "MODEL_KINDS", "ModelSpec",
           "TrainingResult", "build_experiment_model", "needs_renderer", "describe_data", "evaluate_experiment", "flatten_metrics",
           "load_experiment_checkpoint", "make_loss_fn", "make_metrics_fn", "make_predict_fn", "run_evaluation",
           "run_training"]
