# Default pipeline config. Generated from egopressure/config.py (`egopressure config --defaults > configs/default.yaml`); a test keeps them equal.
ingest:
  workers: 2
  compression: none
  gap_factor: 1.5
sync:
  marker_window_px: 3
  marker_ring_px: 4
  min_lit_markers: 3
  edge_margin_px: 2
  spot_radius_px: 3
  spot_pixels: 4
  min_separation: 6.0
  max_tick_residual: 0.25
  timeline: markers
  pad_mode: nearest
  pad_clock: line
  pad_max_offset: 1.0
  noise_floor_kpa: 0.5
tracking:
  blobs:
    background_stride: 6
    threshold_sigma: 8.0
    peak_fraction: 0.3
    min_area_px: 3
    max_area_px: 400
    max_aspect_ratio: 2.0
    min_fill_ratio: 0.4
    centroid_margin_px: 2
    max_blobs: 32
  identification:
    min_markers: 4
    verify_tolerance_px: 1.5
    conspicuous_fraction: 0.5
    search_tolerance_px: 4.0
    max_rotation_defect: 0.15
    basis_quadruples: 40
    unique_markers: 6
    max_hypotheses: 60000
    ambiguity_ratio: 2.0
    min_quad_shape: 0.02
    max_candidates: 14
    max_refinements: 8
    refine_slack: 2
  pose:
    method: ippe
    refine: true
    max_reprojection_error_px: 1.0
  interpolation:
    enabled: true
    max_gap_frames: 30
  prediction:
    enabled: true
    tolerance_px: 6.0
    block_frames: 30
init:
  backend: builtin
  segmenter_input_size: null
  regressor_outputs: {}
  detector_min_score: 0.3
  crop_scale: 1.3
  segment_in_crop: true
  refine_box_from_mask: true
  min_mask_score: 0.3
  min_box_px: 12.0
  triangulation_sigma_px: 4.0
  max_residual_px: 15.0
  keypoint_max_residual_px: 12.0
  keypoint_refine: true
  fit_iterations: 60
  pca_components: 25
  mask_depth_support: true
  mask_support_grow_px: 2
  mask_refine: grabcut
  mask_refine_sure_erode_px: 2
  mask_refine_iterations: 2
  depth_refine: true
  depth_orientation_candidates: true
  depth_all_views: true
  depth_erode_px: 2
  depth_points_per_view: 300
  depth_iterations: 5
  depth_scale_m: 0.004
  depth_min_points: 60
  depth_articulated: true
  depth_articulated_starts: 1
  depth_neutral_start: true
  depth_articulated_rounds: 4
  depth_articulated_iterations: 20
  depth_silhouette_weight: 1.0
  depth_pad_weight: 1.0
  depth_intersection_weight: 1.0e-07
  depth_intersection_rounds: 4
  depth_pca_prior: 1.0e-07
  keying_min_height_m: 0.004
  keying_green_margin: 18.0
  keying_dark_red: 55.0
  threads: 1
  calibration_frame_stride: 2
calibration:
  frame_stride: 2
  lr_betas: 0.1
  weight_betas: 0.2
  betas_start: init
  max_abs_beta: 3.0
  betas_step_by_effect: true
pose:
  render:
    weight_mask: 3.0
    weight_appearance: 1.0
    weight_depth: 1.0
    crop_margin: 1.3
    crop_schedule:
    - - 32
      - 12
    - - 64
      - 20
    blur_sigma: 0.02
    blur_eps: 0.001
    texture_size: 32
    depth_culling: true
    min_mask_pixels: 40
    views: masked
    min_views: 2
  batch_size: 8
  first_batch_iterations_factor: 2.0
  warm_start: true
  revert_diverged: true
  backward_pass: true
  backward_pass_ratio: 1.5
  align_translation: true
  lr_orient: 0.005
  lr_pose: 0.015
  lr_transl: 0.0005
  lr_texture: 0.05
  lr_decay: 1.0
  intersection:
    sigma_mm: 0.5
    cone_height_factor: 2.0
    ignore_adjacent_parts: true
    pad_tolerance_mm: 4.0
  weight_intersection: 0.002
  weight_pad_collision: 0.01
  weight_temporal: 0.0003
  temporal_max_gap_frames: 1
  weight_pose_prior: 0.0
  intersection_every: 6
  n_pca: 25
  betas_fallback: error
shape:
  render:
    weight_mask: 20.0
    weight_appearance: 1.0
    weight_depth: 6.0
    crop_margin: 1.3
    crop_schedule:
    - - 64
      - 10
    blur_sigma: 0.02
    blur_eps: 0.001
    texture_size: 32
    depth_culling: true
    min_mask_pixels: 40
    views: masked
    min_views: 2
  batch_size: 8
  lr_displacement: 0.0002
  lr_pressure: 0.1
  lr_texture: 0.05
  pressure_iterations: 30
  intersection:
    sigma_mm: 0.5
    cone_height_factor: 2.0
    ignore_adjacent_parts: true
    pad_tolerance_mm: 0.5
  weight_intersection: 0.1
  weight_arap: 1.0
  weight_normal: 0.1
  weight_laplacian: 1.0
  weight_offset: 0.5
  weight_pressure: 1.0
  weight_contact: 2.0
  contact_threshold_kpa: 0.5
  pressure_scale_kpa: 10.0
  pressure_uv_size: 224
  max_displacement_m: 0.008
  intersection_every: 5
  pad_supersample: 2
  pressure_bake_init: true
  bake_tolerance_m: 0.003
  contact_reach_m: 0.01
  visibility_tol_m: 0.004
qa:
  crop_size: 64
  crop_margin: 1.3
  depth_culling: true
  min_mask_pixels: 40
  views: masked
  contact_threshold_kpa: 1.0
  pad_supersample: 2
  max_mask_loss: 0.4
  max_depth_loss: 0.5
  min_pressure_contact_iou: 0.3
  max_mpjpe_mm: 20.0
  groundtruth_max_dt_us: 16000
export:
  release_dir: release
  row_group_frames: 8
  compression: zstd
  mask_source: init
  png_compression: 3
assets:
  hand_model: synthetic
  obstacle_boxes:
  - - - -0.125
      - -0.08475
      - 0.0
    - - 0.125
      - 0.08475
      - 0.0065
  - - - -0.175
      - -0.115
      - 0.0065
    - - 0.175
      - 0.102
      - 0.0125
  - - - -0.05
      - -0.05
      - 0.0125
    - - 0.05
      - 0.05
      - 0.0375
  - - - -0.022
      - -0.022
      - 0.0375
    - - 0.022
      - 0.022
      - 0.28
  pad_box:
  - - -0.125
    - -0.08475
    - 0.0
  - - 0.125
    - 0.08475
    - 0.0065
  models:
    segmenter_encoder: null
    segmenter_decoder: null
    regressor: null
    landmarks: null
    detector: null
runtime:
  dask_address: null
  dask_tls: null
  n_workers: 2
  threads_per_worker: 1
  processes: null
  mlflow_tracking_uri: null
  mlflow_experiment: egopressure
  device: auto
  torch_threads: null
  task_retries: 1
  stage_timeout_s:
    default: 3600.0
    init: 18000.0
    calibration: 18000.0
    pose: 18000.0
    shape: 18000.0
