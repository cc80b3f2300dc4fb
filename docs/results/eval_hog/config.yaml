preprocess:
  far_field_fraction: 0.4
  cell_size: 50
  intensity_normalization: none
descriptor:
  name: hog
  scales:
  - 1.0
  - 2.0
  - 4.0
  n_orientations: 8
  ri: local
  normalize: none
  resize: 1/sigma
  wavelength: 2sigma
  window: 6.0
  n_textons: 32
  textons_pixels_per_cell: 100
  textons_scales:
  - 1.0
  - 2.0
  - 4.0
  seed: 0
  chunk_size: 2048
  hog_magnitude: mean
  hog_mirror: true
  conv: auto
  kmeans_iters: 100
  parts:
  - hog
  - gist
  - textons
classifier:
  k: 19
  knn_class_weight: balanced
  intensity_thresholding: adaptive
  it_rules:
  - source: gravel
    target: bedrock
    threshold: null
  classes:
  - sand
  - bedrock
  - gravel
  chunk_size: 8192
  fifo_capacity: 0
  adaptive_rule: loo
  svm_kernel: linear
  svm_C: 0.3
  calibration: isotonic
traffic:
  terrains:
  - bedrock
  - gravel
  - sand
  queue_size: 20
  high_slip_detection: false
  negative_pitch: skip
  slip_threshold: 0.2
  rf_medium: 0.05
  rf_high: 0.65
  es_medium: 0.2
  es_high: 0.5
  reliable_fraction: 0.25
  hsd_alpha: 0.01
  hsd_min_increase: 0.1
  journal_fsync: true
pipeline:
  big_grid: 3
  unknown_threshold: 0.5
  cell_unknown_threshold: 0.0
  slope_reduce: mean
  camera_focal_px: 600.0
  camera_tilt_deg: 30.0
  position_tolerance: 0.5
  high_risk_probability: 0.5
read:
  pds_scaling: auto
  stretch_percentiles:
  - 1.0
  - 99.0
  stretch_range:
  - 0.0
  - 1.0
  max_pixels: 50000000
seed: 0
