# A quick pass over every stage: the same stages and outputs at a fraction of
# the optimisation budget. For smoke runs (`egopressure process --preset quick`)
# and the orchestration tests; not for a dataset.
init:
  refine_box_from_mask: false
  fit_iterations: 20
calibration:
  frame_stride: 4
  pose:
    batch_size: 8
    first_batch_iterations_factor: 1.0
    render:
      crop_schedule: [[24, 4]]
pose:
  batch_size: 8
  first_batch_iterations_factor: 1.0
  render:
    crop_schedule: [[24, 4]]
shape:
  render:
    crop_schedule: [[24, 4]]
  pressure_iterations: 5
