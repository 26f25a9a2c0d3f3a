"""The sensor-only floor of registration accuracy (thesis: 1.13 deg / 1.78 mm on a matt dry femur).

For a simulated frame: the pre-op model at its true pose, seen by the depth camera with nothing in
front of it, only D435 depth noise (and 1 mm quantisation) added, cut to the pixels where the
ground-truth mask shows that bone. Registering such a cloud measures what the sensor alone allows.
"""

from __future__ import annotations

import numpy as np

from ..lib.camera import invert_T
from ..lib.pointcloud import bone_clouds, depth_points_in_color
from .sensor import D435


def sensor_floor_cloud(vertices: np.ndarray, faces: np.ndarray, T_color_model: np.ndarray, sensor: D435,
                       mask: np.ndarray, label: int, rng: np.random.Generator) -> np.ndarray:
    """(N,3) mm color-frame cloud of the true visible surface with sensor noise only."""
    import open3d as o3d

    T_depth_model = invert_T(sensor.T_color_depth) @ T_color_model
    scene = o3d.t.geometry.RaycastingScene()
    v = vertices @ T_depth_model[:3, :3].T + T_depth_model[:3, 3]
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    rays = sensor.depth.pixel_rays()
    o = np.zeros_like(rays)
    t = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, rays], -1).astype(np.float32)))["t_hit"].numpy()
    z = np.where(np.isfinite(t), t * rays[..., 2], 0.0)          # rays have z = 1: t is the z-depth
    hit = z > 0
    z[hit] += rng.normal(0.0, 1.0, hit.sum()) * sensor.depth_sigma_mm(z[hit])
    raw = np.clip(np.round(z), 0, 65535).astype(np.uint16)
    dc = depth_points_in_color(raw, 0.001, sensor.depth, sensor.color, sensor.T_color_depth)
    return bone_clouds(dc, mask, labels={"bone": label}, depth_range_mm=(1.0, 1e9))["bone"]
