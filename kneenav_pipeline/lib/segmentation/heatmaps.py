"""Heatmap landmark targets, the soft-argmax reading and the loss (the ``heatmap`` head: one
channel per landmark).

A sample's target is a (K,3) float32 array of keypoint rows ``u, v, visible``: a point in px of
the network input (pixel centres at integers), moved with the image (mirror, crop, resize,
augmentation as keypoints); ``visible`` 0 where the landmark is labelled not visible in that
frame or left the input, -1 where the frame does not say (no pose for its bone: no presence
target). A point landmark's channel has one keypoint; a *line channel* (``line_channels``) two,
the ends of the line's visible segment, and its target is the segment itself: the ends move as
occlusion cuts the segment, the line does not. Without line channels each end of a line is a
point channel of its own, read by its soft-argmax. :func:`keypoint_pairs` maps the channels to
their keypoints. (On a demo root the line channels did worse, ``landmarks.heatmap.line_fit`` in
assets_config/landmarks.yaml: the labels' visible segments were 3-10 px long in the network's
input, about the band's width, and held no axis to fit.)

Reading a channel's (H,W) logits (DSNT, Nibali et al. 2018, "Numerical coordinate regression with
convolutional neural networks"):

- the map ``P = softmax`` of its logits over the H*W pixels; the point is the expectation of the
  pixel coordinates under P (the soft-argmax: sub-pixel and differentiable);
- the presence logit is a softmax normaliser, ``logsumexp(logits) - log(H*W)`` (the log of a
  channel's mean exp-logit); the presence probability is its sigmoid. With ``presence_maps`` the
  network has 2C outputs and reads it from the second C, maps of their own (:func:`split_logits`);
  without (the first design), from the location map's own level. The softmax ignores that level,
  but its gradient does not: d logsumexp / d logit = the softmax, so every frame labelled "not
  visible" pushes the location map down where it peaks. Where the labels miss visible landmarks
  (a marker pose's depth error failing the visibility test), that taught the map to stay flat: on
  a demo root (2026-12-21, 60 epochs, train s01+s02, median of the per-landmark DL medians at
  640x360) the distal condyles missed by 15-20 px on the training subject itself, and without the
  presence term the median fell from 10.8 to 6.5 px on the unseen s03.

A line channel is read by a line fit weighted by its map (:func:`line_ends`): through the
soft-argmax, along the principal axis of P's covariance, its ends where a uniform segment of
that variance would end (half-length ``sqrt(3 var)``).

Loss (:func:`heatmap_loss`): over the visible channels, ``distance_weight`` times the distance
between the soft-argmax and the target (the point; the nearest point of a line's segment) in
normalised coordinates ``(u/W, v/H)``, plus the Jensen-Shannon divergence between P and the
target's normalised map (:func:`segment_maps`: a Gaussian of ``sigma_px`` on the point, or of the
distance to the segment; it keeps one bump, or one band: a ring of mass around the point would
average to it too); over the channels labelled either way (``visible`` 0 or 1),
the binary cross-entropy of the presence logit against ``visible``. A heatmap of Gaussian targets
trained by a per-pixel BCE (the first try, 2026-12-15) put its peaks on the crop's edges on a demo
root's femur frames. On the demo root of the four-station camera path (femur channels, 30 epochs,
96x128 input, train s01+s02, test s03; px of the input, median) the distance weight 1 gave 11.3
train / 12.7 test, 10 gave 3.6 / 6.2, 30 gave 4.7 / 7.0, and 10 with hue and stronger affine
augmentation 5.4 / 6.4.
"""

from __future__ import annotations

import math

import numpy as np


def point_targets(points, channels: int, shape: tuple[int, int]) -> np.ndarray:
    """(C,3) float32 rows ``u, v, visible`` from ``(channel, (u, v))`` pairs (px of the (H,W) grid
    ``shape``); a point outside the grid, or a channel without one, is not visible."""
    out = np.zeros((channels, 3), np.float32)
    h, w = shape
    for c, (u, v) in points:
        inside = -0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5
        out[c] = (u, v, 1.0) if inside else (0.0, 0.0, 0.0)
    return out


def keypoint_pairs(channels: int, line_channels=()) -> tuple[list[int], list[int]]:
    """(first, second) keypoint index of each of ``channels`` output channels: keypoints in channel
    order, one per channel, two for each of ``line_channels``; a point channel's second is its
    first."""
    lines, first, second, k = set(line_channels), [], [], 0
    for c in range(channels):
        first.append(k)
        second.append(k + 1 if c in lines else k)
        k += 2 if c in lines else 1
    return first, second


def channel_targets(target, channels: int, line_channels=()):
    """((N,C,2) first ends, (N,C,2) second ends, (N,C) visible) of (N,K,3) keypoint targets: a
    line channel is visible (1), not (0) or unknown (-1) as the lower of its two ends is."""
    a, b = keypoint_pairs(channels, line_channels)
    ta, tb = target[:, a], target[:, b]
    return ta[..., :2], tb[..., :2], ta[..., 2].minimum(tb[..., 2])


def soft_argmax(logits):
    """((N,C,2) expected ``u, v`` px, (N,C,H,W) spatial softmax) of (N,C,H,W) logits."""
    import torch

    n, c, h, w = logits.shape
    prob = torch.softmax(logits.flatten(2).float(), -1).view(n, c, h, w)
    us = torch.arange(w, dtype=prob.dtype, device=logits.device)
    vs = torch.arange(h, dtype=prob.dtype, device=logits.device)
    u = (prob.sum(2) * us).sum(-1)
    v = (prob.sum(3) * vs).sum(-1)
    return torch.stack([u, v], -1), prob


def peak_points(prob, radius_px: int = 3):
    """(N,C,2) ``u, v`` px: the centroid of (N,C,H,W) spatial softmax ``prob`` within
    ``radius_px`` (a square window) of its highest pixel. On an unseen image the map can be wide
    or have several bumps, and their mean (:func:`soft_argmax`) falls between them; the mode does
    not."""
    import torch

    n, c, h, w = prob.shape
    flat = prob.flatten(2).argmax(-1)                                  # (N,C)
    pv, pu = (flat // w).to(prob.dtype), (flat % w).to(prob.dtype)
    us = torch.arange(w, dtype=prob.dtype, device=prob.device)
    vs = torch.arange(h, dtype=prob.dtype, device=prob.device)
    near = ((us - pu[..., None]).abs() <= radius_px)[..., None, :] & ((vs - pv[..., None]).abs() <= radius_px)[..., :, None]
    local = prob * near
    mass = local.flatten(2).sum(-1).clamp(min=1e-12)
    u = (local.sum(2) * us).sum(-1) / mass
    v = (local.sum(3) * vs).sum(-1) / mass
    return torch.stack([u, v], -1)


def split_logits(logits, presence_maps: bool = False):
    """((N,C,H,W) location logits, (N,C) presence logits) of a heatmap network's outputs: with
    ``presence_maps`` the first C channels locate and the last C tell presence; else every channel
    does both (:func:`presence_logits` of the location maps)."""
    if not presence_maps:
        return logits, presence_logits(logits)
    c = logits.shape[1] // 2
    return logits[:, :c], presence_logits(logits[:, c:])


def spatial_variance(uv, prob):
    """((N,C) variance of u, (N,C) variance of v, (N,C) covariance of u and v), px^2 of the map:
    the spread of (N,C,H,W) spatial softmax ``prob`` about its (N,C,2) expectation ``uv``
    (:func:`soft_argmax`)."""
    import torch

    h, w = prob.shape[-2:]
    us = torch.arange(w, dtype=prob.dtype, device=prob.device) - uv[..., :1]          # (N,C,W)
    vs = torch.arange(h, dtype=prob.dtype, device=prob.device) - uv[..., 1:]          # (N,C,H)
    var_u = (prob.sum(2) * us ** 2).sum(-1)
    var_v = (prob.sum(3) * vs ** 2).sum(-1)
    cov_uv = (prob * vs[..., :, None] * us[..., None, :]).flatten(2).sum(-1)
    return var_u, var_v, cov_uv


def line_ends(uv: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((n,2,2) ends, (n,) spread across the line) of n maps from their expectations ``uv`` (n,2)
    and covariances ``cov`` (n,2,2) (px^2, any frame): the line through ``uv`` along the principal
    axis, ends ``sqrt(3 x major variance)`` either side (a uniform segment's), ordered by ``v`` then
    ``u``; the spread is the root of the minor variance (px)."""
    evals, evecs = np.linalg.eigh(np.asarray(cov, float))                              # ascending
    axis = evecs[..., :, 1]
    half = np.sqrt(3.0 * np.clip(evals[..., 1], 0.0, None))[..., None]
    ends = np.stack([uv - half * axis, uv + half * axis], -2)
    swap = (ends[:, 0, 1] > ends[:, 1, 1]) | ((ends[:, 0, 1] == ends[:, 1, 1]) & (ends[:, 0, 0] > ends[:, 1, 0]))
    ends[swap] = ends[swap][:, ::-1]
    return ends, np.sqrt(np.clip(evals[..., 0], 0.0, None))


def presence_logits(logits):
    """(N,C) presence logits of (N,C,H,W) logits: ``logsumexp - log(H*W)``."""
    import torch

    h, w = logits.shape[-2:]
    return torch.logsumexp(logits.flatten(2).float(), -1) - math.log(h * w)


def nearest_on_segment(p, a, b):
    """(...,2) the point of each segment ``a``-``b`` (...,2) nearest ``p`` (...,2) (``a`` where
    the segment is a point)."""
    ab = b - a
    t = (((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-12)).clamp(0.0, 1.0)
    return a + t[..., None] * ab


def segment_maps(a, b, shape: tuple[int, int], sigma_px: float):
    """(N,C,H,W) maps of a Gaussian of ``sigma_px`` of each pixel's distance to the segment from
    ``a`` to ``b`` (N,C,2) px, each normalised to sum 1; ``a == b``: the Gaussian on a point."""
    import torch

    h, w = shape
    du = torch.arange(w, dtype=a.dtype, device=a.device) - a[..., :1]               # (N,C,W)
    dv = torch.arange(h, dtype=a.dtype, device=a.device) - a[..., 1:]               # (N,C,H)
    ab = b - a
    eu, ev = ab[..., 0, None, None], ab[..., 1, None, None]                          # (N,C,1,1)
    # the nearest point of the segment, a + t (b - a): t of the projection, clamped to the ends
    # (nearest_on_segment's rule, written per axis so that no (N,C,H,W,2) grid is made)
    t = ((du[..., None, :] * eu + dv[..., :, None] * ev) / (eu * eu + ev * ev).clamp(min=1e-12)).clamp(0.0, 1.0)
    g = torch.exp(-((du[..., None, :] - t * eu) ** 2 + (dv[..., :, None] - t * ev) ** 2) / (2 * sigma_px ** 2))
    return g / g.flatten(2).sum(-1).clamp(min=1e-12)[..., None, None]


def gaussian_maps(uv, shape: tuple[int, int], sigma_px: float):
    """(N,C,H,W) Gaussians of ``sigma_px`` on (N,C,2) points, each normalised to sum 1."""
    return segment_maps(uv, uv, shape, sigma_px)


def heatmap_loss(logits, target, sigma_px: float, distance_weight: float = 10.0, presence_maps: bool = False,
                 line_channels=()):
    """The loss of the module docstring: (N,C,H,W) logits (2C with ``presence_maps``) against
    (N,K,3) keypoint targets (:func:`keypoint_pairs`; K = C without ``line_channels``) (scalar)."""
    import torch
    import torch.nn.functional as F

    logits, presence = split_logits(logits, presence_maps)
    h, w = logits.shape[-2:]
    a, b, state = channel_targets(target.to(logits.device).float(), logits.shape[1], line_channels)
    visible = (state > 0).float()
    known = (state >= 0).float()
    uv, prob = soft_argmax(logits)
    scale = torch.tensor([w, h], dtype=uv.dtype, device=uv.device)
    dist = torch.sqrt((((uv - nearest_on_segment(uv, a, b)) / scale) ** 2).sum(-1) + 1e-12)
    g = segment_maps(a, b, (h, w), sigma_px)
    mid = 0.5 * (prob + g)
    eps = 1e-12
    kl = lambda a: (a * (torch.log(a + eps) - torch.log(mid + eps))).flatten(2).sum(-1)  # noqa: E731
    js = 0.5 * (kl(prob) + kl(g))
    located = ((distance_weight * dist + js) * visible).sum() / visible.sum().clamp(min=1.0)
    presence_bce = F.binary_cross_entropy_with_logits(presence, visible, reduction="none")
    return located + (presence_bce * known).sum() / known.sum().clamp(min=1.0)
