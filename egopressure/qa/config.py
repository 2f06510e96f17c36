"""Config of the QA stage: how the annotation-quality metrics are computed
and the thresholds a frame is flagged at."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from egopressure.assets import AssetsConfig
from egopressure.configbase import ConfigBase
from egopressure.fit.config import RenderObjectiveConfig


class QaConfig(ConfigBase):
    """The QA stage (docs/store-layout.md `qa`): hard-rendered L_M / L_D of
    every stage's mesh, the pressure reprojection error of the shape stage,
    errors against the simulator's ground truth where it exists, flags."""

    crop_size: int = Field(64, ge=8)
    """Side (pixels) of the hand-centred crops the hard L_M / L_D are rendered at."""
    crop_margin: float = Field(1.3, ge=1.0)
    """Crop side as a multiple of the init box's longer side (as the fitting stages)."""
    depth_culling: bool = True
    """Cut the rendered hand where the scene obstacles (`assets.obstacle_boxes`: pad, pedestal) are in front."""
    min_mask_pixels: int = Field(40, ge=1)
    """A view takes part if its hand mask has at least this many pixels (full image)."""
    views: Literal["masked", "triangulated"] = "masked"
    """The views each frame is scored on (`RenderObjectiveConfig.views`): every view with a kept mask
    (as the paper's table, frames x 7 views), or only init's triangulation inliers."""
    assets: AssetsConfig = Field(default_factory=AssetsConfig)
    """The pipeline's `assets` section (hand model, obstacles): derived, set it at the top level."""
    contact_threshold_kpa: float = Field(1.0, ge=0)
    """Pressure above this is contact (PressureVision's 1.0 kPa): the with/without-contact split and contact IoU."""
    pad_supersample: int = Field(2, ge=1, le=8)
    """Sub-pixels per sensel side of the virtual pad render of the pressure map."""
    max_mask_loss: float = Field(0.4, gt=0)
    """Flag bit 1: the shape stage's hard L_M (mean over views) above this."""
    max_depth_loss: float = Field(0.5, gt=0)
    """Flag bit 2: the shape stage's hard L_D (mean over views) above this."""
    min_pressure_contact_iou: float = Field(0.3, ge=0, le=1)
    """Flag bit 4: contact IoU of the rendered vs measured pressure below this (frames with contact in either)."""
    max_mpjpe_mm: float = Field(20.0, gt=0)
    """Flag bit 16 (ground truth only): the shape stage's MPJPE above this, mm."""
    groundtruth_max_dt_us: int = Field(16000, ge=0)
    """A ground-truth pulse matches a timeline frame within this OS-time difference, microseconds."""

    def render_config(self) -> RenderObjectiveConfig:
        """The crops and culling as the fitting stages' render config (no iterations)."""
        return RenderObjectiveConfig(crop_margin=self.crop_margin, crop_schedule=((self.crop_size, 0),),
                                     depth_culling=self.depth_culling,
                                     min_mask_pixels=self.min_mask_pixels, views=self.views, weight_appearance=0.0)


__all__ = ["QaConfig"]
