# Anatomical landmarks: labels, per-landmark U-Nets, predictions (thesis chapter 5)
band_width_px: 9          # label band of a line landmark, px at the frame's resolution
disc_radius_px: 8         # label disc of a point landmark, px
depth_tolerance_mm: 5.0   # a landmark is visible where the measured depth agrees within this
line_step_mm: 1.0
pose: auto                # marker | simulator | auto (marker; simulator pose when a bone has no model-to-anatomy registration)
seed: 0
trials: 4
search_landmark: femur/whitesides_line
search_space:
  epochs: [4, 6, 8]
  learning_rate: [1.0e-5, 5.0e-4]
  dropout: [0.3, 0.7]
  freeze_encoder: [false, true]
  decoder_filters: [16, 32]
  input_size: [[256, 320]]
batch_size: 8
augment: true
min_visible_frames: 5
threshold: 0.5
overlays: 4
