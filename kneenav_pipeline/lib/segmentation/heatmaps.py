"""Heatmap targets and their loss (the ``heatmap`` head: one channel per target point of a bone).

Each channel is one target point: a point landmark, or one end of a line landmark (a line is
read as the segment between its two ends' peaks), where the landmark labels place it in the
frame, and no point where the landmark is not visible (the network learns to stay silent there).
The points are moved with the image (mirror, crop, resize, augmentation as keypoints) and drawn
at the network's input as Gaussians of ``sigma_px`` (px of the network input), peak 1 at the
point: a point outside the crop leaves at most a tail, never a false peak on the crop's edge.
The loss is a binary cross-entropy against these soft targets, each pixel weighted by
``1 + peak_weight * target`` so that the few pixels of a landmark are not drowned by the frame.
"""

from __future__ import annotations

import numpy as np


def gaussian_heatmaps(points, channels: int, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """(C,H,W) float32 targets: ``exp(-d^2 / (2 sigma^2))`` around each ``(channel, (u, v))`` of
    ``points`` (px of this grid, pixel centres at integers); channels without a point are 0."""
    out = np.zeros((channels, *shape), np.float32)
    vv, uu = np.mgrid[: shape[0], : shape[1]].astype(np.float32)
    for c, (u, v) in points:
        g = np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2.0 * sigma_px ** 2))
        out[c] = np.maximum(out[c], g)
    return out


def heatmap_loss(logits, target, peak_weight: float = 20.0):
    """Weighted BCE of (N,C,H,W) logits against (N,C,H,W) soft targets (see the module docstring)."""
    import torch.nn.functional as F

    weight = 1.0 + peak_weight * target
    return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), weight=weight)
