"""Reading a heatmap network: its points in frame pixels and their presence.

The network of a bone (``heatmap`` head, :mod:`..segmentation.heatmaps`) sees the knee's crop: the
box around the frame's bone mask (:func:`..segmentation.roi.mask_box`, the segmentation stage's
region of interest, so both bones share it) at its input size; without a mask with bone, the
whole frame. Each channel's point is its soft-argmax at the input (sub-pixel), mapped back into
the box (pixel centres to pixel centres); its confidence is the presence probability, and its
predicted error the spread of its spatial softmax (the radial RMS distance from the soft-argmax,
scaled to frame pixels: training pulls a confident map to the target Gaussian, a doubtful one
stays wide). A line is the segment between its two ends' points (:mod:`.models`).

Test-time crops (``crops`` > 1): the network also sees the box shifted by 6 % of its size each way
and scaled by 0.9 and 1.1 (:data:`CROP_JITTER`, in that order), each answer mapped back to the
frame; the point is their mean, the presence their mean, and the spread the total variance (the
mean within-map variance plus the variance between the crops' points: where the answer moves with
the crop, the network is less sure than one map says).
"""

from __future__ import annotations

import numpy as np

# (shift u, shift v as shares of the box's size, scale about its centre) of the test-time crops
CROP_JITTER = ((0.0, 0.0, 1.0), (0.06, 0.0, 1.0), (-0.06, 0.0, 1.0), (0.0, 0.06, 1.0), (0.0, -0.06, 1.0),
               (0.0, 0.0, 0.9), (0.0, 0.0, 1.1))


def jittered_box(box: tuple[int, int, int, int], jitter: tuple[float, float, float], shape: tuple[int, int]):
    """``box`` (x0, y0, x1, y1 px) shifted and scaled by ``jitter`` (:data:`CROP_JITTER`), kept
    inside an image of ``shape`` (H, W) and at least 2 px wide and high."""
    x0, y0, x1, y1 = box
    du, dv, scale = jitter
    cu, cv = (x0 + x1) / 2 + du * (x1 - x0), (y0 + y1) / 2 + dv * (y1 - y0)
    hw, hh = scale * (x1 - x0) / 2, scale * (y1 - y0) / 2
    h, w = shape
    nx0, ny0 = int(np.clip(round(cu - hw), 0, w - 2)), int(np.clip(round(cv - hh), 0, h - 2))
    return nx0, ny0, int(np.clip(round(cu + hw), nx0 + 2, w)), int(np.clip(round(cv + hh), ny0 + 2, h))


def bone_box(mask: np.ndarray | None, input_size: tuple[int, int], roi) -> tuple[int, int, int, int] | None:
    """The knee crop of a frame: the ROI box around its bone mask's pixels, None without one."""
    from ..segmentation.roi import mask_box

    if mask is None or roi is None:
        return None
    h, w = input_size
    return mask_box(np.asarray(mask), w / h, roi)


def network_views(images: list[np.ndarray], masks: list, *, upright: bool = False,
                  frame_size: tuple[int, int] | None = None) -> tuple[list, list, list[np.ndarray], list[float]]:
    """(views, their masks, (2,3) affines from view px back to frame px, frame px per view px):
    each frame and its (H,W) 0/1/2 bone mask (or None) as the heatmap network was trained to see
    them. A frame wider than the training frames (``frame_size`` (H, W), the index's) is first
    shrunk to their width (area resampling; pixel centres to pixel centres): the network learnt
    its crops from frames of that scale, and a 1920x1080 frame's crop resampled straight to the
    input is sharper than any it saw. With ``upright``, the view is then turned knee-up
    (:func:`..segmentation.roi.warp_upright`)."""
    import cv2

    from ..segmentation.roi import compose_affine, invert_affine, warp_upright

    views, view_masks, back, px_per = [], [], [], []
    for im, m in zip(images, masks):
        h, w = im.shape[:2]
        A = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        if frame_size is not None and w > frame_size[1]:
            nw, nh = int(frame_size[1]), max(2, int(round(h * frame_size[1] / w)))
            sx, sy = nw / w, nh / h
            A = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]])
            im = cv2.resize(im, (nw, nh), interpolation=cv2.INTER_AREA)
            m = None if m is None else cv2.resize(np.asarray(m, np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST)
        if upright:
            im, m, R = warp_upright(im, m)
            A = compose_affine(R, A)
        views.append(im)
        view_masks.append(m)
        back.append(invert_affine(A))
        px_per.append(float(np.sqrt(abs(np.linalg.det(back[-1][:, :2])))))
    return views, view_masks, back, px_per


def locate_points(model, cfg, images: list[np.ndarray], boxes: list | None = None, *, device=None,
                  batch_size: int = 8, crops: int = 1, reading: str = "mean") -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per RGB frame ((C,2,2) ends ``u, v`` px of the frame, (C,) presence probabilities in [0, 1],
    (C,) spreads in px of the frame): the network on the frame's box (``x0, y0, x1, y1`` px, or
    None: the whole frame), with ``crops`` test-time crops (module docstring; 1: the box alone).
    A point channel's two ends are its point, read by ``reading``: ``mean`` (the soft-argmax) or
    ``peak`` (the map's mode refined in a 7x7 window, :func:`..segmentation.heatmaps.peak_points`),
    its spread the map's (root of the summed variances); a line channel (``cfg.line_channels``)
    is the map-weighted line fit of :func:`..segmentation.heatmaps.line_ends`, its spread the
    map's across the line."""
    if crops > 1:
        jitters = CROP_JITTER[:crops]
        boxes = boxes if boxes is not None else [None] * len(images)
        full = [b or (0, 0, im.shape[1], im.shape[0]) for im, b in zip(images, boxes)]
        many = [jittered_box(b, j, im.shape[:2]) for im, b in zip(images, full) for j in jitters]
        answers = locate_points(model, cfg, [im for im in images for _ in jitters], many, device=device,
                                batch_size=batch_size, reading=reading)
        out = []
        for k in range(len(images)):
            ends, presence, spread = (np.stack(x) for x in zip(*answers[k * len(jitters):(k + 1) * len(jitters)]))
            # a line's ends in the first crop's order (the fit's direction has no sign)
            flipped = np.linalg.norm(ends[:, :, ::-1] - ends[:1], axis=-1).sum(-1) < \
                np.linalg.norm(ends - ends[:1], axis=-1).sum(-1)
            ends[flipped] = ends[flipped][:, ::-1]
            between = ((ends - ends.mean(axis=0)) ** 2).sum(-1).mean(axis=(0, 2))       # (C,) px^2
            out.append((ends.mean(axis=0), presence.mean(axis=0), np.sqrt((spread ** 2).mean(axis=0) + between)))
        return out
    import torch

    from ..segmentation.heatmaps import line_ends, peak_points, soft_argmax, spatial_variance, split_logits
    from ..segmentation.model import to_tensor

    if reading not in ("mean", "peak"):
        raise ValueError(f"heatmap reading must be mean or peak, got {reading!r}")
    dev = device or next(model.parameters()).device
    model.eval()
    h, w = cfg.input_size
    lines = list(getattr(cfg, "line_channels", ()))
    boxes = boxes if boxes is not None else [None] * len(images)
    boxes = [b or (0, 0, im.shape[1], im.shape[0]) for im, b in zip(images, boxes)]
    out = []
    with torch.inference_mode():
        for i in range(0, len(images), batch_size):
            chunk = [im[b[1]:b[3], b[0]:b[2]] for im, b in zip(images[i:i + batch_size], boxes[i:i + batch_size])]
            logits, presence_t = split_logits(model(torch.stack([to_tensor(c, (h, w)) for c in chunk]).to(dev)),
                                              getattr(cfg, "presence_maps", False))
            uv_t, prob = soft_argmax(logits)
            var_u, var_v, cov_uv = (x.cpu().numpy().astype(float) for x in spatial_variance(uv_t, prob))
            mean_uv = uv_t.cpu().numpy().astype(float)
            uv = peak_points(prob).cpu().numpy().astype(float) if reading == "peak" else mean_uv
            presence = torch.sigmoid(presence_t).cpu().numpy().astype(float)
            for k, (x0, y0, x1, y1) in enumerate(boxes[i:i + batch_size]):
                sx, sy = (x1 - x0) / w, (y1 - y0) / h        # frame px per input px
                to_frame = lambda p: np.stack([x0 + (p[..., 0] + 0.5) * sx - 0.5,  # noqa: E731
                                               y0 + (p[..., 1] + 0.5) * sy - 0.5], -1)
                ends = np.repeat(to_frame(uv[k])[:, None], 2, axis=1)                  # (C,2,2)
                spread = np.sqrt(var_u[k] * sx ** 2 + var_v[k] * sy ** 2)
                if lines:
                    cov = np.stack([np.stack([var_u[k] * sx * sx, cov_uv[k] * sx * sy], -1),
                                    np.stack([cov_uv[k] * sx * sy, var_v[k] * sy * sy], -1)], -2)[lines]
                    ends[lines], spread[lines] = line_ends(to_frame(mean_uv[k][lines]), cov)
                out.append((ends, presence[k], spread))
    return out
