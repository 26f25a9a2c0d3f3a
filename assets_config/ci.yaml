# CI preset: tiny sessions that make in a few seconds; overrides per stage.
simulate:
  preset: ci
  subjects: 3
  seconds: 1.0
  sensor: {color_width: 320, color_height: 240, depth_width: 212, depth_height: 120, fps: 30}
  scene: {manual_label_every: 2}
segmentation:
  batch_size: 2
  trials: 1
  search_space: {epochs: [1], input_size: [[64, 96]], decoder_filters: [16]}
  propagation: {epochs: 2, min_steps: 4, input_size: [64, 96]}
  overlays: 2
landmarks:
  trials: 1
  band_width_px: 5
  disc_radius_px: 4
  batch_size: 2
  min_visible_frames: 2
  search_space: {epochs: [1], input_size: [[64, 96]], decoder_filters: [16]}
  heatmap: {epochs: 1, input_size: [64, 96], decoder_filters: 16}
  overlays: 2
