# A quick pass over every stage: the same stages and outputs at a fraction of
# the optimisation budget. For smoke runs (`egopressure process --preset quick`)
# and the orchestration tests; not for a dataset. Init keeps its rigid depth
# fit but skips the articulated one and GrabCut (the tiny session's init: 28 ->
# 8 s on one thread).
init:
  refine_box_from_mask: false
  fit_iterations: 20
  mask_refine: none
  depth_articulated: false
calibration:  # fits with the pose section below
  frame_stride: 4
pose:
  batch_size: 8
  first_batch_iterations_factor: 1.0
  render:
    crop_schedule: [[24, 4]]
shape:
  render:
    crop_schedule: [[24, 4]]
  pressure_iterations: 5
