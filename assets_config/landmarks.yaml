# Anatomical landmarks: labels, the landmark networks, predictions (thesis chapter 5)
# heatmap: one network per bone on the knee crop, every landmark of the bone a channel read by its
# soft-argmax | binary: the thesis's U-Net per landmark (the baseline). `kneenav bench landmarks`
# trains both on the same frames
method: heatmap
heatmap:
  epochs: 30
  max_steps: null        # at most this many optimizer steps (epochs cut to fit); null: every epoch
  learning_rate: 1.0e-3
  # constant | cosine (falling to 0 over the steps). On a demo root (2026-12-25, train s01+s02, unseen s03 at
  # 640x360, seed 0, DL median px of the femur's distal condyles / knee centre / Whiteside's line; the tibia's
  # four missed in most runs): 60 constant 12.0 / 12.0 / 3.2 / 14.5; 60 cosine 14.3 / 24.1 / 3.0 / missed;
  # 40 cosine 22.9 / 28.3 / 3.4 / missed; 40 constant 15.5 / 17.8 / 3.5 / 14.2 (/tmp/lm/probe.py)
  lr_schedule: constant
  dropout: 0.3
  decoder_filters: 32
  input_size: [256, 320]
  sigma_px: 2.0           # the Gaussian the soft-argmax map is pulled toward, px of the network input
  roi_share: 1.0
  roi_margin: 0.35
  # a landmark whose presence probability is lower is reported missing. On the demo's unseen subject
  # (2026-12-15) the presence separated visible from hidden landmarks only weakly (medians 0.23-0.70
  # against 0.14-0.69): at 0.5 the network answered for none of the femur's points
  min_presence: 0.25
  init_from_segmentation: true   # start from the bone segmentation model (needs its decoder filters)
  # each landmark's presence from a map of its own: read from the location map's level (false, the
  # first design) its training flattened the maps. On a demo root (2026-12-21, 60 epochs, train
  # s01+s02, unseen s03, median of the per-landmark DL medians at 640x360, every frame answered):
  # 10.8 px shared, 6.3 px with presence maps and the pose-checked labels
  presence_maps: true
  # a line landmark as one channel whose target is its visible segment, read by a line fit weighted by
  # the map (true), or a channel per end (false). On a demo root (2026-12-22, train s01+s02, 60 epochs,
  # every frame answered) the fit did worse on the unseen s03 at 640x360: Whiteside's line 6.60 px /
  # 18.7 deg -> 14.89 px / 79.2 deg, the A-P axis 5.95 px / 76.5 deg -> 8.59 px / 50.2 deg, the knee
  # centre 4.04 -> 6.27 px. The labels' visible segments are 3-10 px long in the 96x128 input, about the
  # band's width: the map holds no axis to fit
  line_fit: false
  batch_size: null        # frames a step (null: the stage's batch_size below, shared with the binary networks)
  # encoder blocks conv1 ... conv<k> kept at the starting weights (the segmentation model's; applied only
  # when the network starts from trained weights). On a demo root (2026-12-25, batch 8, train s01+s02,
  # 60 epochs, unseen s03 at 640x360, DL median over landmarks, seeds 0 / 1): 3 blocks 7.92 / 11.34 px,
  # 5 (the whole encoder) 7.54 / 8.28 px, and an epoch 1.48x faster (2.43 against 3.59 s, interleaved)
  frozen_blocks: 5
  # turn each frame knee-up (tibia-to-femur direction at the top) before the crop: on the same root
  # it helped the knee centre (5.1 -> 3.1 px) and hurt the A-P axis (3.8 -> 9.2 px); pooled 9.2 -> 10.4
  upright: false
# the fused route: both routes by their predicted errors (lib/landmarks/fusion.py)
fusion:
  geometric_floor_mm: 3.0   # added to the registration's predicted SD (bench floor: 2.83 mm true translation median)
  gate_sigma: 3.0           # farther apart than this many combined SDs: the route with the smaller SD, not the mean
band_width_px: 9          # label band of a line landmark, px at the frame's resolution
# a predicted line whose ends lie closer than this (px at the frame's resolution) has no direction and is
# reported missing: on the demo root of 2026-12-25 the heatmap's two A-P axis ends lay 0.3 px apart in one
# frame of s03 and that line's direction moved 21 -> 83 deg between two runs (error 1.5 -> 19.7 px)
min_line_length_px: 9.0
disc_radius_px: 8         # label disc of a point landmark, px
depth_tolerance_mm: 5.0   # a landmark is visible where the measured depth agrees within this (the pose's offset out)
# a marker pose farther from the measured depth (median over its bone's pixels) labels nothing in that
# frame: on a demo root (2026-12-21) the marker poses' landmark depth was off by up to 130 mm in some frames
max_pose_offset_mm: 10.0
# ... and is off in the image plane too: the depth test under a marker pose takes the best depth within
# this radius (mm on the bone) of the projection. Demo root, s03-s05 (2026-12-22), femoral landmark-frames,
# true pos / false neg / false pos: 0 mm 70/42/7, 3 mm 80/32/12, 6 mm 85/27/12, 9 mm 85/27/14
depth_search_mm: 6.0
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
train_precision: auto  # bf16 mixed precision on a CPU with native bfloat16 (AMX, AVX512-BF16), else fp32
augment: true
min_visible_frames: 5
threshold: 0.5
overlays: 4
# the heatmap network's inference runtime in landmark_predictions and kneenav predict (as segmentation's): auto =
# bfloat16 on a CPU with native bfloat16, else ONNX Runtime; eager on a GPU. The heatmap network on 30
# 1920x1080 frames of a demo root (2026-12-25): eager 59 ms a frame, bf16 27; the located points moved by
# 0.16 px median (95th percentile 0.61, max 1.6) and no landmark changed between answered and missing.
# The binary networks run eager: bf16 moves their thresholded maps' line fits by pixels
inference_runtime: auto
