"""Reading a heatmap network: its points in frame pixels and their presence.

The network of a bone (``heatmap`` head, :mod:`..segmentation.heatmaps`) sees the knee's crop: the
box around the frame's bone mask (:func:`..segmentation.roi.mask_box`, the segmentation stage's
region of interest, so both bones share it) at its input size; without a mask with bone, the
whole frame. Each channel's point is its soft-argmax at the input (sub-pixel), mapped back into
the box (pixel centres to pixel centres); its confidence is the presence probability, and its
predicted error the spread of its spatial softmax (the radial RMS distance from the soft-argmax,
scaled to frame pixels: training pulls a confident map to the target Gaussian, a doubtful one
stays wide). A line is the segment between its two ends' points (:mod:`.models`).
"""

from __future__ import annotations

import numpy as np


def bone_box(mask: np.ndarray | None, input_size: tuple[int, int], roi) -> tuple[int, int, int, int] | None:
    """The knee crop of a frame: the ROI box around its bone mask's pixels, None without one."""
    from ..segmentation.roi import mask_box

    if mask is None or roi is None:
        return None
    h, w = input_size
    return mask_box(np.asarray(mask), w / h, roi)


def locate_points(model, cfg, images: list[np.ndarray], boxes: list | None = None, *, device=None,
                  batch_size: int = 8) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per RGB frame ((C,2) ``u, v`` px of the frame, (C,) presence probabilities in [0, 1], (C,)
    spreads in px of the frame): the network on the frame's box (``x0, y0, x1, y1`` px, or None:
    the whole frame)."""
    import torch

    from ..segmentation.heatmaps import presence_logits, soft_argmax, spatial_variance
    from ..segmentation.model import to_tensor

    dev = device or next(model.parameters()).device
    model.eval()
    h, w = cfg.input_size
    boxes = boxes if boxes is not None else [None] * len(images)
    boxes = [b or (0, 0, im.shape[1], im.shape[0]) for im, b in zip(images, boxes)]
    out = []
    with torch.inference_mode():
        for i in range(0, len(images), batch_size):
            chunk = [im[b[1]:b[3], b[0]:b[2]] for im, b in zip(images[i:i + batch_size], boxes[i:i + batch_size])]
            logits = model(torch.stack([to_tensor(c, (h, w)) for c in chunk]).to(dev))
            uv_t, prob = soft_argmax(logits)
            var_u, var_v = (x.cpu().numpy().astype(float) for x in spatial_variance(uv_t, prob))
            uv = uv_t.cpu().numpy().astype(float)
            presence = torch.sigmoid(presence_logits(logits)).cpu().numpy().astype(float)
            for k, (x0, y0, x1, y1) in enumerate(boxes[i:i + batch_size]):
                sx, sy = (x1 - x0) / w, (y1 - y0) / h        # frame px per input px
                frame_uv = np.empty_like(uv[k])
                frame_uv[:, 0] = x0 + (uv[k][:, 0] + 0.5) * sx - 0.5
                frame_uv[:, 1] = y0 + (uv[k][:, 1] + 0.5) * sy - 0.5
                out.append((frame_uv, presence[k], np.sqrt(var_u[k] * sx ** 2 + var_v[k] * sy ** 2)))
    return out
