# The Blender NeRF-synthetic lego (100 views, 200x200 RGBA, composited on white), read in place.
# No labels and no VLM checkpoint here: the semantic stages need `--set features.checkpoint=PATH`.
name: lego
description: NeRF-synthetic lego, 100 views at 200x200 on white, every 8th held out
scene:
  format: transforms
  path: ../shared/data/lego
  white_background: true
  test_every: 8
  classes: ["lego bulldozer", "background"]
features:
  backend: clip          # needs --set features.checkpoint=PATH (a local CLIP checkpoint)
