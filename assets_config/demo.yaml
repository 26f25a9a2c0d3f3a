# Demo preset: a small cohort that runs end to end on 2 CPU cores in under 15 minutes. Training is
# most of the time (a UNet11 step of 4 images takes ~0.5 s at 96x128 on 2 cores, ~0.9 s at 128x160).
simulate:
  preset: demo
  subjects: 3
  seconds: 2.0
  # depth at the thesis's 848x480: at 424x240 the D435's stereo noise doubles (2.3 mm at 400 mm); a
  # demo run there (2026-12-15) had a sensor floor of 4.7-5.9 deg / 2.2-3.4 mm per session, above the
  # clinical 3 deg / 3 mm, and bench confidence registers whole visible bones within it 64 % of the
  # time at 424x240 against 84 % at 848x480 (RESULTS.md)
  sensor: {color_width: 640, color_height: 360, depth_width: 848, depth_height: 480, fps: 30}
  scene: {manual_label_every: 2}
segmentation:
  batch_size: 4
  trials: 1
  # 20 epochs: on the unseen subject of a demo run (2026-12-15) 16 gave femur / tibia IoU 0.73 / 0.50,
  # 24 gave 0.92 / 0.58 but took the demo to 1058 s with the tibia's registrations and landmark model
  search_space: {epochs: [20], input_size: [[96, 128]], decoder_filters: [16], learning_rate: [5.0e-4, 1.5e-3], freeze_encoder: [false]}
  # 100 steps: at 40 the instance models labelled the femur at IoU 0.13-0.37 against the truth
  # (s01 of a demo run, 2026-12-15); at 120, 0.90 (tibia 0.58-0.62), about 60 s a session
  propagation: {epochs: 6, min_steps: 100, input_size: [96, 128]}
landmarks:
  trials: 1
  # at 96x128 input (a fifth of 640x360) a 6 px disc shrinks to ~1 px and the point models never
  # rise above the threshold; 12 px keeps ~2.5 px after the downscale
  band_width_px: 9
  disc_radius_px: 12
  batch_size: 4
  # 4 epochs (8 until 2026-12-15): the tibia's A-P axis is now visible and trains a model too
  search_space: {epochs: [4], input_size: [[96, 128]], decoder_filters: [16], learning_rate: [3.0e-4, 6.0e-4], freeze_encoder: [false], dropout: [0.3, 0.5]}
  # one network per bone on the knee crop, at the binary models' input size (the crop is seen at
  # about 2.5x the whole frame's scale); 60 epochs: on the five-station camera path (2026-12-21, a
  # demo root's s01+s02, DL median over landmarks of the per-landmark median px at 640x360) 30 missed
  # by 10.9 px on the training subject s01 and 10.1 on the unseen s03, 60 by 4.6 and 10.8 (pooled
  # 11.8 -> 5.2 and 15.4 -> 13.0); a 128x160 input at 30 did worse (16.0 and 11.4)
  # no step budget (heatmap.max_steps): at 600 steps (the 60 epochs of the root's 40 training frames)
  # four training subjects trained in 16.2 s a landmark instead of 33.7, but missed by more on the
  # full-size test subject (`bench landmarks --seconds 2 --train-subjects 2`, 2026-12-22: median over
  # landmarks 66.8 px, Whiteside's line 9.67 mm / 24.6 deg; the root's two subjects, 60 epochs: 31.2 px)
  # batch 8 and conv1-conv3 frozen (the segmentation model's weights): an epoch took 2.00 s instead
  # of 3.13 (medians of 9 epochs, the two interleaved, s01+s02 of a demo root, 2026-12-25); trained
  # for 60 epochs on s01+s02, the unseen s03 at 640x360, DL median over landmarks 7.92 px / 7.72 mm
  # against 10.11 / 9.94 (seed 1 of the same: 8.59 / 12.93; the spread of one training),
  # Whiteside's line 7.92 px / 29 deg against 6.84 / 34; 30 epochs of it missed by more (14.40 px)
  # then the whole encoder frozen (landmarks.yaml frozen_blocks: 5): 7.54 / 8.28 px on seeds 0 / 1 against
  # 7.92 / 11.34 with three blocks, an epoch 2.43 s against 3.59 (interleaved, 2026-12-25)
  heatmap: {epochs: 60, input_size: [96, 128], decoder_filters: 16, batch_size: 8, frozen_blocks: 5}
