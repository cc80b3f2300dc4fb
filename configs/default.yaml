# ASAS-torch default configuration. Every field, with its default; the
# defaults are the thesis's finalised choices or, where SPEC.md says so, the
# choice that measured best on the real Mars cells (see docs/).
# Override any field on the command line: --set descriptor.ri=global
preprocess:
  far_field_fraction: 0.4
  cell_size: 50
  intensity_normalization: none
descriptor:
  name: hog
  scales: [1, 2, 4, 6]
  n_orientations: 8
  ri: local
  normalize: none
  resize: 1/sigma
  wavelength: 2sigma
  window: 6.0
  n_textons: 32
  textons_pixels_per_cell: 100
  textons_scales: [1, 2, 4]
  seed: 0
  mode: cell
  chunk_size: 2048
classifier:
  k: 15
  intensity_thresholding: adaptive
  it_rules:
    - {source: gravel, target: bedrock, threshold: null}
  classes: [sand, bedrock, gravel]
  chunk_size: 8192
  fifo_capacity: 0
  adaptive_rule: loo
  svm_kernel: linear
  svm_C: 3.0
traffic:
  terrains: [bedrock, gravel, sand]
  queue_size: 20
  high_slip_detection: false
  negative_pitch: skip
pipeline:
  big_grid: 3
  unknown_threshold: 0.5
seed: 0
