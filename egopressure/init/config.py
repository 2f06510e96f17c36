"""The init stage's config (`InitConfig`) and the model files it resolves to
(`resolved_models`, from the shared `assets` section): their sha256 is part
of the stage's code version (`StageDef.files`), so pointing the config at
other ONNX files, or replacing a file in place, re-runs init and everything
after it. The algorithm is `egopressure.init.initializer`, the
stage `egopressure.stages.init`."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from egopressure.assets import AssetsConfig, model_path
from egopressure.configbase import ConfigBase

BUILTIN_DIR = Path(__file__).resolve().parents[1] / "models"
"""The versioned built-in models (`egopressure.init.training.build.BUILTIN_MODEL_DIR`)."""
MEDIAPIPE_ONNX = "hand_landmark_full.onnx"
"""File name of the converted MediaPipe landmark model (built by `make models`, not committed)."""


class InitConfig(ConfigBase):
    """Init stage: boxes, regressor, triangulation, segmenter (see the module docstring)."""

    backend: Literal["builtin", "sam+hamer", "mediapipe"] = "builtin"
    """builtin: the platform's models in models/; sam+hamer: the ONNX files below (required);
    mediapipe: MediaPipe hand landmarks (+ the segmenter below or the built-in one)."""
    assets: AssetsConfig = Field(default_factory=AssetsConfig)
    """The pipeline's `assets` section (model files under `assets.models`, the hand model the regressor's
    parameters refer to): derived, set it at the top level."""
    segmenter_input_size: int | None = None
    """Encoder input side L when the ONNX shape is dynamic (SAM: 1024)."""
    regressor_outputs: dict[str, str] = Field(default_factory=dict)
    """Output names of a user's regressor export, e.g. {"pred_cam": "cam"} (HaMeR names by default)."""
    detector_min_score: float = 0.3
    """Detections below this score are dropped (with `assets.models.detector`)."""
    crop_scale: float = Field(1.3, gt=1.0, le=3.0)
    """Crop side / the box's longer side."""
    segment_in_crop: bool = True
    """Feed the segmenter the crop around the box (True) or the whole frame."""
    refine_box_from_mask: bool = True
    """Re-run the regressor on the mask's box."""
    min_mask_score: float = 0.3
    """Views whose predicted mask IoU is below this are left out."""
    min_box_px: float = 12.0
    """Smaller boxes count as no hand."""
    triangulation_sigma_px: float = 4.0
    """Scale of the Cauchy reweighting, pixels."""
    max_residual_px: float = 15.0
    """Views whose root reprojects further than this are rejected as outliers, pixels."""
    keypoint_max_residual_px: float = 12.0
    """Per-keypoint view rejection threshold when triangulating the 21 keypoints, pixels."""
    keypoint_refine: bool = True
    """Refine pose and translation by a MANO fit to the triangulated keypoints."""
    fit_iterations: int = Field(60, ge=1)
    pca_components: int = Field(25, ge=1, le=45)
    """PCA components of `pose_pca` (the paper optimizes 25)."""
    mask_depth_support: bool = True
    """Keep only the mask pixels a depth measurement above the pad lands on (the rig keying's depth
    support): removes the segmenter's spill onto the pad."""
    mask_support_grow_px: int = Field(2, ge=0, le=3)
    """Growth of that depth support, colour pixels (the sensor is coarser; the box keying grows 3)."""
    mask_refine: Literal["none", "grabcut"] = "grabcut"
    """With `mask_depth_support`: sharpen the mask by GrabCut on the view's colours, seeded by the mask and
    the depth support (`egopressure.init.mask_refine`). benchmarks/init.py: mask IoU median 0.930 -> 0.955
    (light-wood pad 0.90 -> 0.943 / 0.958, green 0.967 -> 0.956 / 0.959)."""
    mask_refine_sure_erode_px: int = Field(2, ge=0)
    """Erosion of the segmenter's mask that GrabCut takes as sure hand, colour pixels. 3 erased the
    sure hand of fingers 6-7 px wide, and GrabCut then dropped them where the surround's green
    bounce tints them (demo palm press, far view: mask IoU 0.79 mean; 2 px: 0.96 over the sequence's
    views, benchmarks/init.py unchanged at 0.954 median)."""
    mask_refine_iterations: int = Field(2, ge=1)
    """GrabCut iterations."""
    depth_refine: bool = True
    """Refine root, translation and orientation by a rigid fit of the init hand to the used views'
    depth points inside their masks (`egopressure.init.depth_fit`); `root` is then the fitted wrist."""
    depth_orientation_candidates: bool = True
    """Try every used view's regressor pose (besides the keypoint-refined one) in the depth fit and keep
    the one whose fitted surface explains the depth points best (multi-view consistency)."""
    depth_all_views: bool = True
    """The depth fit takes the depth points and silhouettes of every view whose mask passed
    `min_mask_score`, not only the root triangulation's inliers (a view whose regressor keypoints are off
    still has a good mask and depth)."""
    depth_erode_px: int = Field(2, ge=0)
    """Mask erosion before taking a view's depth pixels (mixed silhouette pixels), colour pixels."""
    depth_points_per_view: int = Field(300, ge=10)
    """Depth points per view kept for the fit (deterministic subsample)."""
    depth_iterations: int = Field(5, ge=1)
    """ICP iterations (correspondence updates) of the rigid depth fit."""
    depth_scale_m: float = Field(0.004, gt=0)
    """Final soft-l1 scale of the depth residuals, metres (the first iteration uses 5x)."""
    depth_min_points: int = Field(60, ge=10)
    """Frames with fewer depth points keep the keypoint-based root."""
    depth_articulated: bool = True
    """After the rigid fit, also fit articulation (the first `pca_components` PCA directions), orientation
    and translation to the depth points and the used views' masks (`fit_mano_to_clouds`)."""
    depth_articulated_starts: int = Field(1, ge=1)
    """The articulated fit starts from each frame's best this many rigid fits (candidate poses) and keeps
    the one with the lowest final cost (fingers of a wrong candidate are a local minimum). Benchmark: 2
    starts 26.0 -> 24.5 mm fingertips at about twice the fit's time, so 1 by default."""
    depth_neutral_start: bool = True
    """The articulated fit also starts from each frame's best rigid fit with the neutral (flat, PCA-mean)
    articulation, keeping the lower final cost: a regressor's articulation with a finger on its
    neighbour's depth is a local minimum the fit cannot leave."""
    depth_articulated_rounds: int = Field(4, ge=1)
    """Correspondence updates of the articulated fit."""
    depth_articulated_iterations: int = Field(20, ge=1)
    """L-BFGS iterations per round."""
    depth_silhouette_weight: float = Field(1.0, ge=0)
    """Weight of the silhouette term (vertices outside a mask, metres at their depth) vs the depth points."""
    depth_pad_weight: float = Field(1.0, ge=0)
    """Weight of the articulated fit's penalty on vertices below the pad top (z > 0)."""
    depth_intersection_weight: float = Field(1e-7, ge=0)
    """Weight (m^2 per mm^2) of the self-intersection penalty L_insec in the articulated fit: 1e-7
    makes a hand with fingers through each other (L_insec ~400 mm^2) cost ten times a 2 mm point fit."""
    depth_intersection_rounds: int = Field(4, ge=0)
    """The last outer rounds of the articulated fit that include it (each round costs about twice as
    much with it; the final cost that ranks the starts always includes it)."""
    depth_pca_prior: float = Field(1e-7, ge=0)
    """Weight of |PCA change|^2 in the articulated fit (the data terms are mean squared metres)."""
    keying_min_height_m: float = 0.004
    keying_green_margin: float = 18.0
    keying_dark_red: float = 55.0
    threads: int = Field(1, ge=1)
    """onnxruntime threads per model (how to run; the output does not depend on it)."""
    calibration_frame_stride: int = Field(2, ge=1)
    """On a β-calibration sequence, initialize only the timeline frames t % k == 0 (the calibration
    fits no others; `CalibrationConfig.frame_stride` must be a multiple of k). 1: every frame."""


# -- model files and the stage key --------------------------------------------------


def resolved_models(cfg: InitConfig | None) -> dict[str, Path]:
    """The model files `cfg` runs, by role (their sha256 is in the stage's code
    version), the hand model's files included."""
    cfg = cfg or InitConfig()
    m, d = cfg.assets.models, BUILTIN_DIR
    files: dict[str, Path] = {}
    if cfg.backend == "sam+hamer":
        missing = [n for n in ("segmenter_encoder", "segmenter_decoder", "regressor") if getattr(m, n) is None]
        if missing:
            raise ValueError(f"init.backend 'sam+hamer' needs assets.models.{', assets.models.'.join(missing)} "
                             f"(ONNX paths)")
    files["segmenter_encoder"] = Path(m.segmenter_encoder or d / "segmenter_encoder.onnx")
    files["segmenter_decoder"] = Path(m.segmenter_decoder or d / "segmenter_decoder.onnx")
    if cfg.backend == "mediapipe":
        files["landmarks"] = Path(m.landmarks or d / MEDIAPIPE_ONNX)
    else:
        files["regressor"] = model_path(m.regressor) if m.regressor else d / "pose_regressor.onnx"
    if m.detector is not None:
        files["detector"] = Path(m.detector)
    return {**files, **cfg.assets.hand_model_files()}


__all__ = ["BUILTIN_DIR", "MEDIAPIPE_ONNX", "InitConfig", "resolved_models"]
