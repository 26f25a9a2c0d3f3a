"""Bone segmentation: TernausNet UNet11 (model), data and augmentation, training, metrics, search."""
