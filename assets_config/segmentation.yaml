# Bone segmentation: TernausNet UNet11, leave-one-subject-out CV search, final training
batch_size: 10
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
