"""Fusing the two landmark routes of a frame by their predicted errors.

Each route comes with an error model, an SD in px of the color frame:

- geometric (the registered model's landmark, only where the frame's registration passed the
  success test): :func:`geometric_sd_mm` at the landmark, divided by the mm a pixel spans at the
  landmark's depth. The registration's predicted SDs (:mod:`..registration.uncertainty`: sensor
  noise over the confirmed surface) leave out the sensor's floor (the device's flatness and scale
  error, ``kneenav bench floor``), so the floor is added in quadrature.
- learned (heatmap networks): the spread of the channel's spatial softmax
  (:func:`.heatmap.locate_points`). The binary baseline has none (NaN).

:func:`fuse`: one route alone is taken as it is. Both, with finite SDs: if they disagree by more
than ``gate_sigma`` combined SDs, one of them is wrong and the one with the smaller SD is taken;
else their inverse-variance weighted mean (lines endpoint by endpoint, the learned ends put in the
geometric ends' order), with SD ``1 / sqrt(1/sd_g^2 + 1/sd_l^2)``. Both, without a learned SD: the
geometric one (a passed registration beats a network that cannot say how sure it is).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RouteEstimate:
    """One route's landmark in a frame: ``points_px`` (1,2) point or (2,2) line ends (u, v px);
    ``sd_px`` its predicted error (px; NaN: no error model); ``point_mm`` (3,) the point in the
    camera frame (mm) when the route gives one (None: read it from the depth image)."""

    points_px: np.ndarray
    sd_px: float
    point_mm: np.ndarray | None = None


def geometric_sd_mm(trans_sd_mm: float, rot_sd_deg: float, lever_mm: float, floor_mm: float) -> float:
    """Predicted error (mm) of a registered model's landmark ``lever_mm`` from the point the
    translation SD holds at: ``sqrt(floor^2 + trans_sd^2 + (rot_sd [rad] * lever)^2)``. NaN SDs
    (a pose without evidence) give NaN."""
    rot_mm = np.radians(rot_sd_deg) * lever_mm
    return float(np.sqrt(floor_mm ** 2 + trans_sd_mm ** 2 + rot_mm ** 2))


def _in_order_of(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """A line's two ends swapped when that brings them nearer ``reference``'s ends."""
    if len(points) != 2:
        return points
    kept = np.linalg.norm(points - reference, axis=1).sum()
    swapped = np.linalg.norm(points[::-1] - reference, axis=1).sum()
    return points[::-1] if swapped < kept else points


def fuse(geometric: RouteEstimate | None, learned: RouteEstimate | None,
         gate_sigma: float = 3.0) -> tuple[RouteEstimate | None, str]:
    """(the fused estimate or None, its source: ``geometric`` | ``dl`` | ``both`` | "")."""
    if geometric is None or learned is None:
        only = geometric or learned
        return only, ("" if only is None else "geometric" if only is geometric else "dl")
    sd_g, sd_l = geometric.sd_px, learned.sd_px
    if not (np.isfinite(sd_g) and np.isfinite(sd_l)):
        return geometric, "geometric"
    learned_pts = _in_order_of(np.asarray(learned.points_px, float), np.asarray(geometric.points_px, float))
    apart_px = float(np.linalg.norm(learned_pts - geometric.points_px, axis=1).mean())
    if apart_px > gate_sigma * np.hypot(sd_g, sd_l):
        return (geometric, "geometric") if sd_g <= sd_l else (learned, "dl")
    w_g, w_l = 1.0 / sd_g ** 2, 1.0 / sd_l ** 2
    pts = (w_g * geometric.points_px + w_l * learned_pts) / (w_g + w_l)
    p_mm = None
    if geometric.point_mm is not None and learned.point_mm is not None:
        p_mm = (w_g * geometric.point_mm + w_l * learned.point_mm) / (w_g + w_l)
    return RouteEstimate(pts, float(1.0 / np.sqrt(w_g + w_l)), p_mm), "both"
