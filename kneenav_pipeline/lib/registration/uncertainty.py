"""How tightly does the depth image pin a pose down? The predicted error of a registration from the
surface the sensor confirms and the sensor's noise (the Fisher information of point-to-plane ICP).

For the confirmed model pixels (camera frame, mm) p_i with unit surface normals n_i and a small
motion (w in rad, t in mm) about the centroid c of those pixels, the point-to-plane residual is

    r_i = n_i . (w x (p_i - c) + t) = J_i [w; t],   J_i = [(p_i - c) x n_i,  n_i]   (1x6)

With independent noise of SD sigma_i, the least-squares estimate has the covariance
(sum_i J_i^T J_i / sigma_i^2)^-1 (Censi 2007, "An accurate closed-form estimate of ICP's
covariance", at the optimum). Here sigma_i = sigma(z_i), the stereo noise along the ray (its
component along the normal is smaller: the bound is conservative). A D435's depth error is not
independent: it is a smooth field (README, "The simulated sensor": 1/e at 12 px of the depth
camera on the real frame), so the m pixels of one correlation area, m = pi r_e^2 for a correlation
with 1/e distance r_e (the integral of exp(-r^2 / r_e^2)), carry the information of one. The
covariance is inflated by m. It leaves out what no single frame can show: the device's own
flatness and scale error (the sensor floor of `kneenav bench floor`).

Returned: the largest rotation SD over all axes (deg) and the largest translation SD at the
centroid over all directions (mm); a near-singular information (a plane, a cylinder) gives inf.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PoseUncertainty:
    rot_sd_deg: float        # largest rotation SD, any axis
    trans_sd_mm: float       # largest translation SD at the confirmed surface's centroid, any direction
    independent_samples: float   # confirmed pixels / pixels per correlation area


def pose_uncertainty(points_mm: np.ndarray, normals: np.ndarray, sigma_mm: np.ndarray,
                     pixels_per_correlation_area: float = 1.0) -> PoseUncertainty:
    """The predicted SD of a pose fitted to ``points_mm`` (N,3 camera frame, mm) with unit
    ``normals`` (N,3) and per-point noise ``sigma_mm`` (N,) or a scalar, the noise shared by
    ``pixels_per_correlation_area`` neighbouring points (>= 1; 1 = independent noise)."""
    p = np.asarray(points_mm, float).reshape(-1, 3)
    n = np.asarray(normals, float).reshape(-1, 3)
    m = max(1.0, float(pixels_per_correlation_area))
    if len(p) < 6:
        return PoseUncertainty(float("inf"), float("inf"), len(p) / m)
    s = np.broadcast_to(np.asarray(sigma_mm, float), (len(p),))
    J = np.concatenate([np.cross(p - p.mean(axis=0), n), n], axis=1) / s[:, None]
    info = J.T @ J / m
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        return PoseUncertainty(float("inf"), float("inf"), len(p) / m)
    if not np.all(np.isfinite(cov)) or np.linalg.cond(info) > 1e12:
        return PoseUncertainty(float("inf"), float("inf"), len(p) / m)
    rot = np.linalg.eigvalsh(cov[:3, :3]).max()
    trans = np.linalg.eigvalsh(cov[3:, 3:]).max()
    return PoseUncertainty(float(np.degrees(np.sqrt(max(rot, 0.0)))), float(np.sqrt(max(trans, 0.0))), len(p) / m)
