# Replica room0 (NICE-SLAM rendering, frames 0-19) read in place from ../shared/data.
# It has no per-pixel labels and no VLM checkpoint ships here: the semantic stages need
# `--set features.checkpoint=PATH` (a local CLIP checkpoint); the geometry stages run as is.
name: room0
description: Replica room0, 20 frames at 300x170, every 5th held out
scene:
  format: replica
  path: ../shared/data/replica/room0
  downscale: 4
  test_every: 5
features:
  backend: clip          # needs --set features.checkpoint=PATH (a local CLIP checkpoint)
depth: {source: dataset}  # the capture's own depth: the CRR chain need not wait for splat_rgb
