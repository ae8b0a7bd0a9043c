# `make study`: the base of every study scene (apps/study.py sets scene.synthetic.layout=family and
# scene.synthetic.seed per scene, from readers/synthetic.py SPLITS). Small, so the study can finish on a CPU.
name: study
description: procedural family rooms, 128x96, 32 training views + 4 views on a held-out path
scene:
  format: synthetic
  synthetic: {layout: family, width: 128, height: 96, num_views: 32, novel_views: 4}
features:
  model: v2
depth: {source: dataset}  # the capture's own depth: the CRR chain need not wait for splat_rgb
splat_rgb:
  train: {iterations: 300, max_gaussians: 12000}
  init_depth_points: 12000
splat_semantic:
  iterations: 200
