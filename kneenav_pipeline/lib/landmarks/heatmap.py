"""Reading a heatmap network: maps in frame pixels, and the geometry in them.

The network of a bone (``heatmap`` head, :mod:`..segmentation.heatmaps`) sees the knee's crop: the
box around the frame's bone mask (:func:`..segmentation.roi.mask_box`, the segmentation stage's
region of interest, so both bones share it) at its input size; its maps are resized back into
the box and are 0 outside it. Without a mask with bone, the whole frame.

- a point: the peak of its channel; below ``min_peak`` a miss. Sub-pixel: the centroid of the heat
  above half the peak within ``window_px`` of it (the soft-argmax of the peak's neighbourhood).
- a line: the segment between its two ends, each a point channel (:mod:`.models`).

The confidence is the peak value (a probability: the network's own belief that the landmark is
there).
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


def heatmaps(model, cfg, images: list[np.ndarray], boxes: list | None = None, *, device=None,
             batch_size: int = 8) -> list[np.ndarray]:
    """(C,H,W) float32 maps in each frame's pixels: the network on each frame's box (or the whole
    frame where the box is None), resized back into the box, zero outside."""
    import cv2

    from ..segmentation.predict import probabilities_at_input

    dev = device or next(model.parameters()).device
    model.eval()
    boxes = boxes if boxes is not None else [None] * len(images)
    crops = [im if b is None else im[b[1]:b[3], b[0]:b[2]] for im, b in zip(images, boxes)]
    out = []
    for im, b, p in zip(images, boxes, probabilities_at_input(model, crops, cfg.input_size, dev, batch_size)):
        if b is None:
            out.append(p)
            continue
        full = np.zeros((p.shape[0], *im.shape[:2]), np.float32)
        x0, y0, x1, y1 = b
        full[:, y0:y1, x0:x1] = np.stack([cv2.resize(c, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
                                          for c in p])
        out.append(full)
    return out


def read_point(heat: np.ndarray, min_peak: float = 0.3, window_px: float = 6.0) -> tuple[np.ndarray | None, float]:
    """((2,) (u, v) px or None, peak) of a point's map (see the module docstring)."""
    peak = float(heat.max())
    if peak < min_peak:
        return None, float("nan")
    v0, u0 = np.unravel_index(int(np.argmax(heat)), heat.shape)
    r = int(np.ceil(window_px))
    ys = slice(max(v0 - r, 0), min(v0 + r + 1, heat.shape[0]))
    xs = slice(max(u0 - r, 0), min(u0 + r + 1, heat.shape[1]))
    w = np.clip(heat[ys, xs] - 0.5 * peak, 0.0, None)
    vv, uu = np.mgrid[ys, xs]
    near = (uu - u0) ** 2 + (vv - v0) ** 2 <= window_px ** 2
    w = w * near
    if w.sum() <= 0:
        return np.array([float(u0), float(v0)]), peak
    return np.array([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()]), peak
