# Validation rooms of the demo's config: the fixed room (the demo's furniture) with a validation seed
# (readers/synthetic.py split_of: fixed-layout seeds 100-111; the seed moves jitters, colours and the
# camera path), simulator v1 as the demo, at a reduced size so `python -m apps.study validate` can run
# several of them: 128x96, 32 views (every 8th a test view), 500 RGB iterations. Never the demo itself.
name: val-fixed
description: built-in fixed room, validation seeds (set scene.synthetic.seed), 128x96, 32 views
scene:
  format: synthetic
  synthetic: {layout: fixed, seed: 100, width: 128, height: 96, num_views: 32}
  test_every: 8
depth: {source: dataset}  # the capture's own depth: the CRR chain need not wait for splat_rgb
splat_rgb:
  train: {iterations: 500, max_gaussians: 15000}
  init_depth_points: 15000
