# The demo: our built-in synthetic room (open3d ray casting), with exact depth and labels.
# Its 2D VLM features are SIMULATED from the ground-truth labels (see README).
name: demo
description: built-in procedural room, 160x120, 48 views, every 8th a test view
scene:
  format: synthetic
  synthetic: {width: 160, height: 120, num_views: 48}   # the room (readers/synthetic.py RoomOptions)
  test_every: 8
depth: {source: dataset}  # the capture's own depth: the CRR chain need not wait for splat_rgb
splat_rgb:
  train:                 # the 3DGS fit (gaussians/config.py); `--set splat_rgb.train.iterations=...`
    iterations: 1500     # raise for sharper colour; every schedule scales with it
    max_gaussians: 40000 # starts full: SfM points + pixels lifted with the exact depth (init: auto)
  init_depth_points: 40000
