# invoke render defaults (render.config.RenderConfig). Flags and key=value overrides win.
# Follows the paper for the view count (12 virtual views per instance, docs/method.md §10); intrinsics are the
# Kinect ones of the official augmented data (docs/method.md §9.9), scaled to the resolution.
source: synthetic
out: out/render
body: anny
instances: 8
views: 12
renderer: raster
resolution: [512, 384]
workers: 1
seed: 0
visibility_filter: true
min_visible_ratio: 0.3
layout: suite
color_format: jpg
cameras:
  elevation_deg: [-10.0, 45.0]
  fill: [0.4, 0.8]
  lookat_jitter_m: 0.05
  roll_deg: 5.0
