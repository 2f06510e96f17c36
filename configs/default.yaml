# Default pipeline config. Generated from egopressure/config.py (`egopressure config --defaults > configs/default.yaml`); a test keeps them equal.
ingest:
  workers: 2
  compression: lzf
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
init:
  backend: builtin
  segmenter_encoder: null
  segmenter_decoder: null
  segmenter_input_size: null
  regressor: null
  regressor_outputs: {}
  landmarks: null
  detector: null
  detector_min_score: 0.3
  hand_model: null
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
  mask_and_keying: true
  mask_keying_grow_px: 1
  depth_refine: true
  depth_orientation_candidates: true
  depth_erode_px: 2
  depth_points_per_view: 300
  depth_iterations: 5
  depth_scale_m: 0.004
  depth_min_points: 60
  depth_articulated: false
  depth_articulated_iterations: 20
  depth_silhouette_weight: 0.3
  keying_min_height_m: 0.004
  keying_green_margin: 18.0
  keying_dark_red: 55.0
  threads: 1
runtime:
  dask_address: null
  n_workers: 2
  threads_per_worker: 1
  processes: null
  mlflow_tracking_uri: null
  mlflow_experiment: egopressure
  device: auto
  torch_threads: null
  task_retries: 1
