"""Refinement: robust point-to-plane ICP, and a second one with the depth image's points on the
posed model's visible surface (the bone seen beyond the segmentation mask). Camera frame, mm."""

from __future__ import annotations

import numpy as np

from ..camera import Intrinsics
from ..depth_reads import depth_at
from .icp import IcpSettings, point_to_plane_icp
from .model import PreparedModel
from .params import RegistrationParams
from .scene import prepare_scene


def icp(scene_pts: np.ndarray, model: PreparedModel, T0: np.ndarray, prm: RegistrationParams,
        coarse: bool = True) -> np.ndarray:
    """T_scene_model after robust point-to-plane ICP from ``T0`` (:mod:`.icp`: Tukey loss, k = 2
    ``prm.sensor_sigma_mm``; correspondences within 4 x the inlier threshold; the model's cached
    correspondence grid; coarse to fine, or without ``coarse`` only the fine stage: from a pose
    already within a few mm, where the coarse stage's wide scale would let a loose fit slide)."""
    settings = IcpSettings(tukey_k_mm=2.0 * prm.sensor_sigma_mm, max_corr_mm=4.0 * prm.inlier_threshold_mm,
                           iterations=prm.icp_iterations, coarse_points=300 if coarse else 0)
    return point_to_plane_icp(scene_pts, model.grid, T0, settings,
                              np.random.default_rng(prm.seed))


def depth_support_points(T_cam_model: np.ndarray, model: PreparedModel, depth_mm: np.ndarray, intr: Intrinsics, *,
                         delta_mm: float = 4.0, margin_px: int = 3, max_incidence_deg: float = 70.0) -> np.ndarray:
    """(N,3) camera-frame points of the depth image that lie on the posed model's visible surface
    (within ``delta_mm`` of it, away from its silhouette and grazing parts): the bone the sensor
    sees beyond the segmentation mask, for a refinement that the mask's extent does not limit."""
    view = model.view(T_cam_model, intr, max_incidence_deg)
    u, v = view.pixels(margin_px)
    zm = view.depth_at(u, v)
    z = depth_at(depth_mm, np.stack([u, v], axis=1).astype(float))
    ok = np.isfinite(z) & (np.abs(z - zm) <= delta_mm)
    u, v, z = u[ok], v[ok], z[ok]
    return np.stack([(u - intr.ppx) / intr.fx * z, (v - intr.ppy) / intr.fy * z, z], axis=1)


def refine_with_depth(T: np.ndarray, scene_points: np.ndarray, model: PreparedModel, depth_mm: np.ndarray,
                      intr: Intrinsics, prm: RegistrationParams, iterations: int = 2) -> np.ndarray:
    """Robust ICP again, on the segmented points plus the depth-image points that lie on the posed
    model's visible surface (:func:`depth_support_points`): a small or leaky mask no longer limits
    how much of the exposed bone constrains the pose."""
    for _ in range(iterations):
        extra = depth_support_points(T, model, depth_mm, intr)
        if len(extra) < 50:
            break
        both, _ = prepare_scene(np.concatenate([scene_points, extra]), None, prm.voxel_mm, with_normals=False)
        T = icp(both, model, T, prm)
    return T
