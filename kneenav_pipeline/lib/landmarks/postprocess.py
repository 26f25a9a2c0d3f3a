"""Landmark network outputs to geometry, and the errors against a reference (thesis 5.1.2).

Lines (Whiteside's line, the tibial AP axis): a weighted total-least-squares line through the
largest connected component of the thresholded probability map (weights: the probabilities), its
extent the span of the component's pixels along it. Points: the probability-weighted centroid of
the largest component. Errors: for a line, the mean orthogonal distance of the reference segment's
two endpoints to the fitted line (px) and the angle between them (deg, 0-90); for a point, the
pixel distance, and in mm on the bone surface (the predicted pixel back-projected with the
measured depth, against the reference 3D point).

A segment shorter than :data:`MIN_LINE_PX` (the label band's width; the landmark stage's
``min_line_length_px``) has no direction: predicted, it is reported missing
(:mod:`.models`); as the reference, its angle is not scored (NaN), while the distances of its ends
to the predicted line still are. On the demo's cohort (2026-12-25, 27 frames at 640x360) the visible
segment of the tibial A-P axis had a median length of 3.2 px, down to 0.2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..depth_reads import depth_at


MIN_LINE_PX = 9.0      # px at the frame's resolution: the label band's default width


@dataclass
class LineFit:
    """A 2D line (px): ``centre`` (2,), unit ``direction`` (2,), ``endpoints`` (2,2) of its support."""

    centre: np.ndarray
    direction: np.ndarray
    endpoints: np.ndarray
    pixels: int = 0

    @classmethod
    def through(cls, a: np.ndarray, b: np.ndarray) -> "LineFit":
        a, b = np.asarray(a, float), np.asarray(b, float)
        d = b - a
        n = np.linalg.norm(d)
        return cls((a + b) / 2, d / n if n > 0 else np.array([1.0, 0.0]), np.stack([a, b]))


def largest_component(mask: np.ndarray) -> np.ndarray:
    """(H,W) bool: the largest 8-connected component of ``mask`` (all False when empty)."""
    import cv2

    m = np.asarray(mask, np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return np.zeros(m.shape, bool)
    return lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


def _support(prob: np.ndarray, threshold: float, min_pixels: int):
    comp = largest_component(np.asarray(prob) >= threshold)
    v, u = np.nonzero(comp)
    if len(u) < min_pixels:
        return None
    return np.stack([u, v], axis=1).astype(float), np.asarray(prob, float)[v, u]


def fit_line(prob: np.ndarray, threshold: float = 0.5, min_pixels: int = 3) -> LineFit | None:
    """Weighted TLS line through the largest component of ``prob >= threshold``; None when it has
    fewer than ``min_pixels`` pixels (a miss)."""
    s = _support(prob, threshold, min_pixels)
    if s is None:
        return None
    xy, w = s
    c = (w[:, None] * xy).sum(0) / w.sum()
    d = xy - c
    cov = (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / w.sum()
    evals, evecs = np.linalg.eigh(cov)
    direction = evecs[:, -1]                       # largest spread: the line; smallest: its normal
    t = d @ direction
    return LineFit(c, direction, np.stack([c + t.min() * direction, c + t.max() * direction]), len(xy))


def support_confidence(prob: np.ndarray, threshold: float = 0.5) -> float:
    """Mean probability over the largest component of ``prob >= threshold`` (the pixels a fit
    uses); NaN when no pixel reaches the threshold."""
    s = _support(prob, threshold, 1)
    return float("nan") if s is None else float(s[1].mean())


def fit_point(prob: np.ndarray, threshold: float = 0.5, min_pixels: int = 1) -> np.ndarray | None:
    """(2,) probability-weighted centroid (u, v) of the largest component, px; None on a miss."""
    s = _support(prob, threshold, min_pixels)
    if s is None:
        return None
    xy, w = s
    return (w[:, None] * xy).sum(0) / w.sum()


def line_errors(reference_endpoints: np.ndarray, fit: LineFit, min_line_px: float = 0.0) -> tuple[float, float]:
    """(mean orthogonal distance of the two reference endpoints to the fitted line (px), angle
    between the reference segment and the line (deg, 0-90); NaN when the reference is shorter than
    ``min_line_px``, px: its direction is noise)."""
    e = np.asarray(reference_endpoints, float)
    normal = np.array([-fit.direction[1], fit.direction[0]])
    dist = np.abs((e - fit.centre) @ normal)
    ref = e[1] - e[0]
    n = np.linalg.norm(ref)
    if n < min_line_px:
        return float(dist.mean()), float("nan")
    cos = abs(ref @ fit.direction) / n if n > 0 else 1.0
    return float(dist.mean()), float(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))))


def surface_point_mm(uv_px: np.ndarray, depth_mm: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(3,) camera-frame point (mm) on the surface seen at pixel ``uv_px`` (undistorted pinhole
    ray times the measured depth, 5x5 median); NaN without depth."""
    uv = np.asarray(uv_px, float).reshape(1, 2)
    z = depth_at(depth_mm, uv)[0]
    ideal = intr.undistort_pixels(uv)[0]
    return np.array([(ideal[0] - intr.ppx) / intr.fx * z, (ideal[1] - intr.ppy) / intr.fy * z, z])


def mm_per_px(z_mm: float | np.ndarray, intr: Intrinsics) -> float | np.ndarray:
    """Size of one pixel on a fronto-parallel surface at depth ``z_mm`` (mm)."""
    return np.asarray(z_mm, float) / ((intr.fx + intr.fy) / 2)
