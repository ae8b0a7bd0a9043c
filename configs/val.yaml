# Validation scene: the synthetic room with another seed (another furniture layout and textures).
# Choices of thresholds and negatives are made here, never on the demo that the README reports.
name: val
description: built-in procedural room, seed 1, 160x120, 48 views, every 8th a test view
scene:
  format: synthetic
  synthetic: {seed: 1, width: 160, height: 120, num_views: 48}
  test_every: 8
depth: {source: dataset}  # the capture's own depth: the CRR chain need not wait for splat_rgb
splat_rgb:
  train: {iterations: 1500, max_gaussians: 40000}
  init_depth_points: 40000
