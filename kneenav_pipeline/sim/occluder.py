"""An analytic scene for depth-to-color alignment: a plane behind a square occluder.

The depth camera at the origin looks down +z at a 60 mm square at 350 mm in front of a plane at
600 mm; the color camera sits ``baseline_mm`` to its right (+x), looking the same way. The depth
image is exact (no noise), and for every color pixel the truth says whether the color camera sees
the square there: what an alignment's z-buffer must reproduce (``lib.pointcloud``).
"""

from __future__ import annotations

import numpy as np

from ..lib.camera import Intrinsics, make_T

SQUARE_HALF_MM, SQUARE_Z_MM, PLANE_Z_MM = 30.0, 350.0, 600.0


def occluder_scene(depth: Intrinsics, color: Intrinsics, baseline_mm: float = 50.0):
    """(raw depth (Hd,Wd) uint16 in mm, T_color_depth (4,4), (Hc,Wc) bool: the color pixel's ray
    meets the square)."""
    u, v = np.meshgrid(np.arange(depth.width) + 0.0, np.arange(depth.height) + 0.0)
    x, y = (u - depth.ppx) / depth.fx, (v - depth.ppy) / depth.fy
    on_square = (np.abs(x * SQUARE_Z_MM) <= SQUARE_HALF_MM) & (np.abs(y * SQUARE_Z_MM) <= SQUARE_HALF_MM)
    raw = np.where(on_square, SQUARE_Z_MM, PLANE_Z_MM).astype(np.uint16)
    uc, vc = np.meshgrid(np.arange(color.width) + 0.0, np.arange(color.height) + 0.0)
    xc, yc = (uc - color.ppx) / color.fx, (vc - color.ppy) / color.fy
    sees_square = ((np.abs(baseline_mm + xc * SQUARE_Z_MM) <= SQUARE_HALF_MM)
                   & (np.abs(yc * SQUARE_Z_MM) <= SQUARE_HALF_MM))
    return raw, make_T(t=[-baseline_mm, 0, 0]), sees_square


def leaked_points(dc, sees_square: np.ndarray) -> int:
    """Plane points a ``lib.pointcloud.DepthInColor`` keeps visible on color pixels where the color
    camera sees the square (background leaking through the occluder)."""
    plane = np.abs(dc.points_mm[:, 2] - PLANE_Z_MM) < 1.0
    inside = dc.pixel >= 0
    return int((dc.visible & plane & inside & sees_square.ravel()[np.maximum(dc.pixel, 0)]).sum())
