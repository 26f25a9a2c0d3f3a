# CI preset: tiny sessions that make in a few seconds; overrides per stage.
simulate:
  preset: ci
  subjects: 3
  seconds: 1.0
  sensor: {color_width: 320, color_height: 240, depth_width: 212, depth_height: 120, fps: 30}
segmentation:
  batch_size: 2
  trials: 1
  search_space: {epochs: [1], input_size: [[64, 80]], decoder_filters: [16]}
landmarks:
  trials: 1
