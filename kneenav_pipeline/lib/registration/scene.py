"""The scene side of registration: the cloud checked (units, degeneracy), voxelized, with normals.

Points in the camera frame (camera at the origin looking down +z), mm.
"""

from __future__ import annotations

import numpy as np


def cloud_problem(points_mm: np.ndarray) -> str:
    """Why a cloud cannot be registered ("" when it can): a spread of a few mm is another unit
    (metres), and a planar or linear patch constrains no full pose (ICP would slide it onto any flat
    region). ``points_mm``: (N,3) finite points."""
    p = np.asarray(points_mm, float)
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False) / np.sqrt(len(p))
    if sv[0] < 2.0:     # a bone surface seen at 0.1-1 m spans centimetres
        return (f"cloud spread {sv[0]:.3g} mm is no bone surface: wrong units (metres?); "
                f"register takes millimetres")
    if sv[2] < 0.05 * sv[0] or sv[2] < 1.0:
        return f"degenerate cloud: spread {sv.round(1).tolist()} mm along its axes (planar or linear)"
    return ""


def prepare_scene(points_mm: np.ndarray, normals: np.ndarray | None, voxel_mm: float,
                  with_normals: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """(points, normals) of the cloud voxel-downsampled at ``voxel_mm``; normals kept when given,
    else estimated (radius 2.5 voxels), and oriented toward the camera at the origin. Without
    ``with_normals``: (points, None), for ICP, which uses the model's normals."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_mm, float)))
    if normals is not None and with_normals:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    pc = pc.voxel_down_sample(voxel_mm)
    if not with_normals:
        return np.asarray(pc.points), None
    if normals is None or not pc.has_normals():
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel_mm, max_nn=30))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return np.asarray(pc.points), np.asarray(pc.normals)
