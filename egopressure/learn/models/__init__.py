"""Pressure-estimation models of the EgoPressure benchmarks.

- `PressureVisionNet` (image-projected pressure; RGB or RGB + 2.5D keypoints)
- `PressureFormer` (hand-projected pressure on the UV map)
- `build_model(name, preset, **overrides)`, checkpoints, force-class losses.
"""

from egopressure.learn.models.checkpoint import (
    Checkpoint,
    WeightsReport,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_pretrained_weights,
    save_checkpoint,
)
from egopressure.learn.models.keypoint_map import HAND_BONES, KeypointDepthMapConfig, keypoint_depth_map
from egopressure.learn.models.losses import (
    PRESSURE_FORMER_W1_COARSE_UV,
    PRESSURE_FORMER_W2_PRESSURE,
    coarse_uv_pressure_loss,
    composite_no_pressure_background,
    contact_class_weights,
    force_class_cross_entropy,
    pressure_former_loss,
    pressure_loss,
)
from egopressure.learn.models.pressure_former import (
    PressureFormer,
    PressureFormerConfig,
    PressureFormerLoss,
    PressureFormerOutput,
    pressure_former_predict_uv,
)
from egopressure.learn.models.pressure_vision_net import (
    PressureVisionNet,
    PressureVisionNetConfig,
    pressure_vision_loss,
    pressure_vision_predict,
)
from egopressure.learn.models.registry import PRESETS, build_model, build_model_from_config, list_models, model_config
from egopressure.hand.uv import UVLayout, UVScatter, synthetic_uv_layout

__all__ = [
    "Checkpoint", "WeightsReport", "latest_checkpoint", "list_checkpoints", "load_checkpoint",
    "load_pretrained_weights", "save_checkpoint",
    "HAND_BONES", "KeypointDepthMapConfig", "keypoint_depth_map",
    "PRESSURE_FORMER_W1_COARSE_UV", "PRESSURE_FORMER_W2_PRESSURE", "coarse_uv_pressure_loss",
    "composite_no_pressure_background", "contact_class_weights", "force_class_cross_entropy", "pressure_former_loss", "pressure_loss",
    "PressureFormer", "PressureFormerConfig", "PressureFormerLoss", "PressureFormerOutput",
    "pressure_former_predict_uv",
    "PressureVisionNet", "PressureVisionNetConfig", "pressure_vision_loss", "pressure_vision_predict",
    "PRESETS", "build_model", "build_model_from_config", "list_models", "model_config",
    "UVLayout", "UVScatter", "synthetic_uv_layout",
]
