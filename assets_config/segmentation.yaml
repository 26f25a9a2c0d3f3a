# Bone segmentation: TernausNet UNet11, leave-one-subject-out CV search, final training
batch_size: 10
train_precision: auto  # bf16 mixed precision on a CPU with native bfloat16 (AMX, AVX512-BF16), else fp32
seed: 0
device: auto            # auto | cpu | cuda
trials: 8
augment: true
vgg11_weights: null     # path to a torchvision-format VGG11 ImageNet state dict (optional)
search_space:
  epochs: [4, 8, 12]
  learning_rate: [1.0e-5, 1.0e-3]   # log-uniform range
  dropout: [0.0, 0.7]
  freeze_encoder: [false, true]
  decoder_filters: [16, 32]
  input_size: [[256, 320]]
propagation:            # the thesis's semi-supervised labels, one model per bone instance (session)
  frames_per_instance: 100   # K manual frames, spread evenly over the session
  holdout_every: 5           # every 5th manual frame is held out to measure agreement (0: none)
  epochs: 12
  min_steps: 300           # fitting one instance from few frames needs steps, not epochs
  learning_rate: 1.0e-3
  decoder_filters: 16
  input_size: [256, 320]
overlays: 6             # bone_masks: prediction-vs-label overlay PNGs per session
inference_runtime: auto  # bone_masks, propagated_labels, kneenav predict: bf16 on a CPU with native bfloat16, else ONNX Runtime; eager on a GPU (bench segmentation-speed)
# propagated_labels on this runtime (2026-12-25, a demo root's 30-frame 1920x1080 session and s03 at 640x360,
# one training, each chunk predicted both ways): 118 -> 60 and 62 -> 26 ms a frame, 99.997 % and 99.996 % of
# the pixels of the same class as eager float32's
# The knee region of interest (lib/segmentation/roi.py): this share of the training images are crops
# around the bones; prediction segments the whole frame, then the crop around the bones it found
# (grown roi_margin of their extent each side) at the input size. bench segmentation measures it
# against whole frames (benchmarks/RESULTS.md).
roi_share: 0.75
roi_margin: 0.35
class_weights: inverse_sqrt   # CE weighted by 1/sqrt(class pixel share): without it a crop-trained model
                              # found no bone on whole frames (IoU 0 on the held-out subject)
