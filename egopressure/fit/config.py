"""Typed configs of the fitting stages: β-calibration, pose optimization and
shape refinement (the paper's "Annotation refinement").

Every weight, learning rate, iteration count and schedule lives here, with
its unit. Weights multiply losses whose units are given in
`egopressure.fit.losses` (mask / depth IoU losses and normal consistency are
dimensionless, appearance is an MSE of [0, 1] colours, geometry terms are in
millimetres, the temporal term in millimetres per frame^2).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from egopressure.assets import AssetsConfig
from egopressure.configbase import ConfigBase

class RenderObjectiveConfig(ConfigBase):
    """The render objective L_R (paper, supplementary eq. render_loss) and the
    hand-centred crops it is evaluated on."""

    weight_mask: float = Field(1.0, ge=0)
    """lambda_M, weight of the mask IoU loss L_M (dimensionless)."""
    weight_appearance: float = Field(1.0, ge=0)
    """lambda_A, weight of the appearance MSE L_A (colours in [0, 1])."""
    weight_depth: float = Field(1.0, ge=0)
    """lambda_D, weight of the depth volumetric IoU loss L_D (dimensionless)."""
    crop_margin: float = Field(1.3, ge=1.0)
    """Side of the square crop around the hand box, as a multiple of the box's longer side."""
    crop_schedule: tuple[tuple[int, int], ...] = ((32, 12), (64, 20))
    """Coarse-to-fine levels: (crop side in pixels, Adam iterations) per level, run in order. The
    pose stage's default: the warm-started batches need little of the coarse level, and the 64-px
    level is where the fit converges (see `PoseConfig.render` for the measurements)."""
    blur_sigma: float = Field(0.02, gt=0)
    """Soft-silhouette width, pixels^2 of the crop at its level (DIB-R exp(-d^2 / sigma) outside faces).
    The DIB-R halo adds about sqrt(pi sigma) / 2 pixels around the silhouette (0.63 px at 0.5,
    0.28 px at 0.1, 0.13 px at 0.02), which the IoU losses offset by shrinking or moving the hand:
    at hand crops of 32-64 px that is a few per cent of its size. On the tiny simulated session 0.5
    -> 0.1 took the pose MPJPE from 5.3 to 3.1 mm and the calibrated shape's V2V from 3.4 to 2.0 mm.
    On the demo session at 0.1, the soft silhouette of the ground-truth hand covered 4% more pixels
    than its hard one, and a fit started at the ground truth drifted to 2.3 mm MPJPE (QA L_M 0.049 ->
    0.058). The pose stage at 0.1 / 0.02 / 0.01 / 0.005 (QA L_M and tips, index press; palm press):
    0.0580, 3.43 mm; 0.0624, 2.80 mm / 0.0532, 3.01; 0.0573, 2.72 / 0.0526, 3.01; 0.0578, 2.88 /
    0.0527, 3.05; 0.0574, 2.82. The shape stage's L_M is the same at 0.5 and 0.02 (its displacement
    is a fraction of a millimetre)."""
    blur_eps: float = Field(1e-3, gt=0, lt=0.5)
    """Coverage below which a face is not kept at a pixel (sets the blur radius)."""
    texture_size: int = Field(32, ge=4)
    """Side (texels) of the appearance texture shared by all views and frames of a batch."""
    depth_culling: bool = True
    """Cut the rendered mask, depth and appearance where the scene obstacles (`assets.obstacle_boxes`) are in
    front (M_dc = 1[D_o > R_D])."""
    min_mask_pixels: int = Field(40, ge=1)
    """A view is usable for a frame if its hand mask has at least this many pixels (full image)."""
    views: Literal["masked", "triangulated"] = "masked"
    """Which views of a frame are fitted: "masked", every view whose mask init kept (init's
    `mask_views`, the paper's all static views); "triangulated", only the inliers of init's root
    triangulation (`views_used`). The triangulation rejects a view whose regressor keypoints are off,
    which says nothing about its mask or depth: on the demo's index press it dropped the two nearest
    cameras in every frame, and fitting them took the pose stage's MPJPE from 3.33 to 2.65 mm."""
    min_views: int = Field(2, ge=1)
    """Frames with fewer usable views are not annotated (kept at their initial pose and flagged)."""

    @field_validator("crop_schedule")
    @classmethod
    def _schedule(cls, v):
        if not v:
            raise ValueError("crop_schedule: at least one (size, iterations) level")
        for size, iters in v:
            if size < 8 or iters < 0:
                raise ValueError(f"crop_schedule: size must be >= 8 and iterations >= 0, got ({size}, {iters})")
        return v


class IntersectionConfig(ConfigBase):
    """The mesh intersection loss L_insec: colliding triangle pairs from a
    broad phase over triangle boxes and an exact narrow phase, penalised with
    the conical distance field of Tzionas et al.; plus the pad's collision box."""

    sigma_mm: float = Field(0.5, gt=0)
    """Penetration depth (mm) where the penalty turns from quadratic to linear."""
    cone_height_factor: float = Field(2.0, gt=0)
    """Height of each receiver triangle's cone into the mesh, in circumradii."""
    ignore_adjacent_parts: bool = True
    """Skip pairs of triangles on the same or on parent/child skinning parts (skin folds at joints)."""
    pad_tolerance_mm: float = Field(4.0, ge=0)
    """Penetration of the collision box that costs nothing (soft tissue compresses; the pose
    stage's mesh has no displacement to flatten it), mm."""


class PoseConfig(ConfigBase):
    """Pose optimization: 25 PCA pose coefficients, global orientation and
    translation per frame, temporal batches of B frames over all static
    views; objective L_R + L_insec (+ pad collision box) + L_temp."""

    assets: AssetsConfig = Field(default_factory=AssetsConfig)
    """The pipeline's `assets` section (hand model, obstacles, pad box): derived, set it at the top level."""
    render: RenderObjectiveConfig = Field(default_factory=lambda: RenderObjectiveConfig(weight_mask=3.0))
    """The render objective and crops. Measured on the demo session at blur_sigma 0.1 (pose stage
    alone, every masked view, QA L_M over those views / MPJPE / 3D tips, index press then palm
    press; s per frame, one thread, two runs at once): the former 24 + 12 iterations at 32 / 64 px,
    lr_decay 0.5, lambda_M 1:
    0.0646 / 2.65 / 4.25 mm and 0.0643 / 1.76 / 2.97 mm, 1.15 s; lr_decay 1: 0.0610 / 2.43 / 4.07 and
    0.0645 / 1.77 / 2.92, 1.13 s; with lambda_M 2: 0.0594 / 2.37 / 4.06 and 0.0628 / 1.73 / 2.88,
    1.21 s; lambda_M 3 and 12 + 20 iterations (the defaults): 0.0578 / 2.10 / 3.53 and 0.0606 / 1.60
    / 2.60, 1.30 s. 24 + 24 iterations at lambda_M 1 reached 0.0594 / 2.32 / 3.91 at 2.0 s; lambda_D
    2 did not help (0.0590 / 2.29 / 3.94)."""
    batch_size: int = Field(8, ge=1)
    """B, consecutive frames optimized together (temporal continuity inside a batch)."""
    first_batch_iterations_factor: float = Field(2.0, ge=1.0)
    """The first batch (cold start from init) runs this many times the schedule's iterations."""
    warm_start: bool = True
    """Also start a batch's orientation and articulation from the previous batch's last frame
    (translation: init plus the previous batch's median correction); each frame keeps the start
    with the lowest objective (L_R + intersection + pad terms)."""
    revert_diverged: bool = True
    """A frame the iterations leave with a higher objective than its start keeps its start (flag 8)."""
    backward_pass: bool = True
    """After the batches, optimize the first batch's frames that ended above `backward_pass_ratio` x the
    second batch's median objective once more, from the second batch's first frame (the first batch has
    no predecessor to warm-start from); each frame keeps the lower objective."""
    backward_pass_ratio: float = Field(1.5, ge=1.0)
    """See `backward_pass`."""
    align_translation: bool = True
    """Before the render iterations, move each frame's translation so that the rendered
    silhouettes' centroids and median depths match the observed ones (Gauss-Newton, no rasterizer gradients)."""
    lr_orient: float = Field(0.005, gt=0)
    """Adam learning rate of the global orientation, rad (Adam's first steps are about this
    size in every coordinate: 4x larger made the first iterations overshoot and some frames diverge)."""
    lr_pose: float = Field(0.015, gt=0)
    """Adam learning rate of the 25 PCA coefficients (dimensionless, ~rad)."""
    lr_transl: float = Field(0.0005, gt=0)
    """Adam learning rate of the translation, metres (0.5 mm per step; `align_translation` does the coarse move)."""
    lr_texture: float = Field(0.05, gt=0)
    """Adam learning rate of the appearance texture."""
    lr_decay: float = Field(1.0, gt=0, le=1)
    """Learning rates are multiplied by this at every new crop level (1: none; 0.5 left the 64-px level
    short of converging, see `render`)."""
    intersection: IntersectionConfig = Field(default_factory=IntersectionConfig)
    """Collision detection and penalty."""
    weight_intersection: float = Field(0.002, ge=0)
    """Weight of the self-intersection loss L_insec (conical distance field, mm^2)."""
    weight_pad_collision: float = Field(0.01, ge=0)
    """Weight of the pad collision-box term (squared penetration below the pad top, mm^2)."""
    weight_temporal: float = Field(0.0003, ge=0)
    """Weight of L_temp (second-order joint differences, mm per frame^2). Demo session, the pose stage
    alone re-run on the same init and calibration, QA L_M / tips after pose: 0.001 -> palm press
    0.0567 / 2.74 mm, index press 0.0531 / 3.12 mm; 0.0003 -> 0.0554 / 2.70 mm and 0.0532 / 3.16 mm;
    0.0001 -> 0.0558 / 2.71 mm and 0.0538 / 3.35 mm. (The β-calibration's strided frames have no
    triplets within `temporal_max_gap_frames`, so this weight does not reach it.)"""
    temporal_max_gap_frames: int = Field(1, ge=1)
    """L_temp counts a triplet of fitted frames only where both timeline gaps are at most this many
    frames (1: consecutive captures, as the paper; a strided subset then has no temporal term)."""
    weight_pose_prior: float = Field(0.0, ge=0)
    """l2 on the PCA coefficients (0: off, as in the paper)."""
    intersection_every: int = Field(6, ge=1)
    """Re-detect colliding triangle pairs every this many iterations (the penalty is evaluated every iteration)."""
    n_pca: int = Field(25, ge=1, le=45)
    """PCA components of the articulation (paper: 25)."""
    betas_fallback: Literal["error", "init"] = "error"
    """Without a calibration result: "error" (the default) or use init's betas (median over frames), flagged."""


class CalibrationConfig(ConfigBase):
    """β-calibration on a participant's calibration sequence: MANO betas
    (l2-regularized) optimized jointly with per-frame pose and translation,
    with the pose-optimization objective."""

    pose: PoseConfig = Field(default_factory=PoseConfig)
    """The pipeline's `pose` section: the objective, schedule and batches calibration fits with (derived, with
    its assets; set `pose.*`)."""
    frame_stride: int = Field(2, ge=1)
    """Optimize the usable timeline frames t % k == 0 of the calibration sequence (betas need a subset;
    a multiple of `InitConfig.calibration_frame_stride`, the frames init initializes there)."""
    lr_betas: float = Field(0.1, gt=0)
    """Adam learning rate of the betas (units of beta; with `betas_step_by_effect`, of the beta that moves the mesh most)."""
    weight_betas: float = Field(0.2, ge=0)
    """l2 regularization weight on the betas (sum of squares). Measured (canonical-pose V2V of the
    calibrated shape vs the simulator's truth): 0.002 -> 1.97 mm on the tiny session (noisy init betas)
    but 8.57 mm on the demo session (the betas absorbed pose errors of the turning hand; pose MPJPE
    6.04 mm after it); 0.2 -> 1.18 mm and 1.20 mm (pose MPJPE 3.33 mm)."""
    betas_start: Literal["zero", "init"] = "init"
    """Start from zero betas or from init's (median over frames)."""
    max_abs_beta: float = Field(3.0, gt=0)
    """Betas are clamped to [-max, max] after each step."""
    betas_step_by_effect: bool = True
    """Scale each beta's Adam step by how far it moves the mesh (mean vertex displacement per unit,
    relative to the largest): Adam's step ignores the gradient's size, so otherwise a beta the
    silhouettes barely see drifts (under the l2 pull and noise) as fast as one they see."""

    @property
    def assets(self) -> AssetsConfig:
        """The assets of the pose section it fits with."""
        return self.pose.assets


class ShapeConfig(ConfigBase):
    """Shape refinement: pose and translation fixed; per-vertex displacement
    along the normals of the pose-stage mesh and the pressure UV map T_P;
    objective L_R + L_G + the virtual pressure render."""

    assets: AssetsConfig = Field(default_factory=AssetsConfig)
    """The pipeline's `assets` section (hand model, obstacles, pad box): derived, set it at the top level."""
    render: RenderObjectiveConfig = Field(default_factory=lambda: RenderObjectiveConfig(
        crop_schedule=((64, 10),), blur_sigma=0.02, weight_mask=20.0, weight_depth=6.0))
    """The render objective and crops. lambda_M 20, lambda_D 6 so that L_R holds its own against the
    geometry and contact terms (mm units: a 1 mm contact residual costs 2, a pixel of silhouette
    ~0.001 x lambda_M), and the pose stage's thin halo (blur 0.02; at 0.5 the soft silhouette's halo
    disagreed with the hard one, and a larger lambda_M made the hard L_M worse). Demo session, the
    shape stage alone on the same pose result, QA L_M / L_D after pose -> after shape, V2V vs the
    simulator's truth, pressure contact IoU (index press; palm press):
    the former blur 0.5, lambda 1 / 1, 14 iterations, lr_displacement 1e-4: 0.0532 / 0.0676 ->
    0.0539 / 0.0685 (both rise, all in the contact frames), V2V 1.697 -> 1.695 mm, IoU 0.936;
    0.0554 / 0.0608 -> 0.0554 / 0.0608, 1.584 -> 1.573 mm. Blur 0.02 alone: the same; lambda_M 10
    at blur 0.5: 0.0581 / 0.0713 in the contact frames (0.0563 / 0.0704 before); blur 0.02, lambda
    20 / 6, 14 iterations: 0.0504 / 0.0648, 1.696 mm, 0.933; 0.0525 / 0.0579, 1.568 mm; 30 / 10:
    0.0489 / 0.0632 but V2V 1.698 mm (above the pose stage's). These defaults (10 iterations at
    lr_displacement 2e-4): 0.0501 / 0.0646, 1.697 mm, IoU 0.952; 0.0518 / 0.0572, 1.568 mm."""
    batch_size: int = Field(8, ge=1)
    """Frames refined together (they share the appearance texture)."""
    lr_displacement: float = Field(2e-4, gt=0)
    """Adam learning rate of the displacement, metres (Adam's steps are about this long, so the default
    schedule moves a vertex at most ~2 mm). At 1e-4 and 10 iterations (at most 1 mm) the index press's
    pressure contact IoU fell from 0.952 to 0.903 (see `render`). An earlier measurement, at blur 0.5
    and lambda 1 / 1, vs 3e-4: index press L_M 0.0632 -> 0.0608 and L_D 0.0801 -> 0.0775 (pose stage:
    0.0603 / 0.0769), pressure contact IoU 0.933 -> 0.983; palm press L_M 0.0985 -> 0.0980."""
    lr_pressure: float = Field(0.1, gt=0)
    """Adam learning rate of the pressure UV map (units of pressure_scale_kpa)."""
    lr_texture: float = Field(0.05, gt=0)
    """Adam learning rate of the appearance texture."""
    pressure_iterations: int = Field(30, ge=0)
    """Extra Adam iterations on T_P alone after the joint ones (cheap: no camera views rendered)."""
    intersection: IntersectionConfig = Field(default_factory=lambda: IntersectionConfig(pad_tolerance_mm=0.5))
    """Collision detection and penalty (the displaced mesh may not sink into the pad)."""
    weight_intersection: float = Field(0.1, ge=0)
    """L_insec weight (mm^2), self-intersection and the pad collision box."""
    weight_arap: float = Field(1.0, ge=0)
    """L_arap weight: mean | |e*| - |e_p| | over edges, mm, against the pose-stage mesh."""
    weight_normal: float = Field(0.1, ge=0)
    """L_n weight: 1 - cos between normals of faces sharing an edge."""
    weight_laplacian: float = Field(1.0, ge=0)
    """L_lap weight: change of the uniform-Laplacian coordinates against the pose-stage mesh, mm."""
    weight_offset: float = Field(0.5, ge=0)
    """L_offset weight: mean squared displacement, mm^2."""
    weight_pressure: float = Field(1.0, ge=0)
    """Weight of MSE(rendered pressure, measured pressure), in units of pressure_scale_kpa."""
    weight_contact: float = Field(2.0, ge=0)
    """Weight of the L1 pull of rendered depth to the pad plane where pressure > contact_threshold_kpa, mm."""
    contact_threshold_kpa: float = Field(0.5, ge=0)
    """Measured pressure above this counts as contact (the paper's noise floor)."""
    pressure_scale_kpa: float = Field(10.0, gt=0)
    """Unit of the optimized pressure values (keeps the MSE near 1)."""
    pressure_uv_size: int = Field(224, ge=8)
    """Side of the pressure UV map T_P (the release: 224)."""
    max_displacement_m: float = Field(0.008, gt=0)
    """Displacements are clamped to [-max, max] metres after each step."""
    intersection_every: int = Field(5, ge=1)
    """Re-detect colliding triangle pairs every this many iterations."""
    pad_supersample: int = Field(2, ge=1, le=8)
    """The virtual pad camera renders each sensel as f x f sub-pixels and averages them (1: one sample per cell)."""
    pressure_bake_init: bool = True
    """Start T_P from the measured grid baked onto the pose mesh's lowest surface (False: from 0)."""
    bake_tolerance_m: float = Field(0.003, gt=0)
    """A texel's surface point is on the lowest surface if within this of the rendered height, metres."""
    contact_reach_m: float = Field(0.01, gt=0)
    """The contact term pulls only contact cells whose rendered height is below this, metres: a surface
    farther off is a pose error that displacement cannot fix (the QA flags the frame instead)."""
    visibility_tol_m: float = Field(0.004, gt=0)
    """visible_vertices: a vertex is visible in a view if within this of the hard render's depth, metres."""


__all__ = ["CalibrationConfig", "IntersectionConfig", "PoseConfig", "RenderObjectiveConfig", "ShapeConfig"]
