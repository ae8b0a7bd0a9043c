# The demo: our built-in synthetic room (open3d ray casting), with exact depth and labels.
# Its 2D VLM features are SIMULATED from the ground-truth labels (see README).
name: demo
description: built-in procedural room, 160x120, 48 views, every 8th a test view
scene:
  format: synthetic
  width: 160
  height: 120
  num_views: 48
  test_every: 8
splat_rgb:
  iterations: 1000       # ~80 s on 2 cores; raise for sharper colour (1500 -> +0.5 dB)
