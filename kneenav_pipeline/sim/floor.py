"""The sensor-only floor of registration accuracy (thesis: 1.13 deg / 1.78 mm on a matt dry femur).

For a simulated frame: the pre-op model at its true pose, seen by the depth camera with nothing in
front of it, measured by the session's D435 model (its noise, and with ``device`` its own flatness,
scale bias and true calibration; no tissue, no occluders), aligned to color with the recording's
nominal calibration and cut to the pixels where the ground-truth mask shows that bone.
Registering such a cloud measures what the sensor alone allows.
"""

from __future__ import annotations

import numpy as np

from ..lib.camera import invert_T
from ..lib.pointcloud import bone_clouds, depth_points_in_color
from .sensor import D435, DeviceErrors


def sensor_floor_cloud(vertices: np.ndarray, faces: np.ndarray, T_color_model: np.ndarray, sensor: D435,
                       mask: np.ndarray, label: int, rng: np.random.Generator,
                       device: DeviceErrors | None = None) -> np.ndarray:
    """(N,3) mm color-frame cloud of the true visible surface, measured by the sensor alone."""
    import open3d as o3d

    device = device or sensor.device(None)
    T_depth_model = invert_T(device.T_color_depth_true) @ T_color_model
    scene = o3d.t.geometry.RaycastingScene()
    v = vertices @ T_depth_model[:3, :3].T + T_depth_model[:3, 3]
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    rays = sensor.depth.pixel_rays()
    o = np.zeros_like(rays)
    t = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, rays], -1).astype(np.float32)))["t_hit"].numpy()
    z = np.where(np.isfinite(t), t * rays[..., 2], 0.0)          # rays have z = 1: t is the z-depth
    # the sensor alone: its noise and its own errors; no grazing, specular or edge losses
    raw = sensor.measure_depth(z, np.ones_like(z), np.zeros(z.shape, bool), rng, device=device)
    dc = depth_points_in_color(raw, 0.001, sensor.depth, sensor.color, sensor.T_color_depth)
    return bone_clouds(dc, mask, labels={"bone": label}, depth_range_mm=(1.0, 1e9))["bone"]
