"""Femur and tibia together: two registered bones may not occupy the same space.

A flipped femur whose shaft the tibia and soft tissue hide from the camera passes the free-space
test of :mod:`.confidence` (nearer measurements are occlusions, not evidence). It cannot pass this
one: with the condyles matched and the shaft turned distally, the posed femur runs through the
tibia. ``interpenetration`` is the fraction of one bone's surface samples that lie inside the
other posed bone deeper than a tolerance (the joint space and a registration error of a few mm
must not count).
"""

from __future__ import annotations

import numpy as np


def inside_depth_mm(raycaster, points_model_mm: np.ndarray) -> np.ndarray:
    """(N,) how deep each point (model frame, mm) lies inside the mesh of ``raycaster``
    (an Open3D RaycastingScene; 0 outside): unsigned distance where the ray-parity occupancy says
    inside. Parity works on meshes with small holes, where a signed distance would not."""
    import open3d as o3d

    q = o3d.core.Tensor(np.asarray(points_model_mm, np.float32))
    occupied = raycaster.compute_occupancy(q, nsamples=3).numpy() > 0.5
    dist = raycaster.compute_distance(q).numpy()
    return np.where(occupied, dist, 0.0)


def interpenetration(T_cam_a: np.ndarray, surface_a_model: np.ndarray, T_cam_b: np.ndarray, raycaster_b,
                     tolerance_mm: float = 3.0) -> float:
    """Fraction of bone a's surface samples (``surface_a_model``, (N,3) in a's model frame, mm)
    that lie more than ``tolerance_mm`` inside bone b, both posed in the camera frame."""
    pts = np.asarray(surface_a_model, float)
    if not len(pts):
        return 0.0
    T_b_a = np.linalg.inv(T_cam_b) @ T_cam_a
    in_b = pts @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    return float((inside_depth_mm(raycaster_b, in_b) > tolerance_mm).mean())
