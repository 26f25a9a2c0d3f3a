"""Synthetic bone views for registration tests and benchmarks: the camera-visible part of a posed
mesh, with D435-like depth noise and segmentation-leak outliers (mm, camera frame)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..lib.camera import Intrinsics, invert_T, look_at


@dataclass
class BoneView:
    points_mm: np.ndarray     # (N,3) camera frame
    T_cam_model: np.ndarray   # ground truth
    visible_fraction: float   # visible surface area / total (approximate, by sample count)
    outlier_fraction: float


def render_view(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, *, distance_mm: float = 400.0,
                intr: Intrinsics | None = None, noise_sigma_mm: float = 1.0, outlier_fraction: float = 0.2,
                view_dir: np.ndarray | None = None, target_mm: np.ndarray | None = None) -> BoneView:
    """Ray-cast the mesh from a camera ``distance_mm`` from its centroid, along ``view_dir`` (model
    frame; random in the front hemisphere by default) toward ``target_mm`` (default the centroid),
    keep the hits, add Gaussian depth noise
    along the rays and ``outlier_fraction`` leak points (a band of tissue around the bone)."""
    import open3d as o3d

    intr = intr or Intrinsics.from_hfov(320, 240, 60)
    centre = vertices.mean(axis=0) if target_mm is None else np.asarray(target_mm, float)
    if view_dir is None:
        v = rng.normal(size=3)
        v[1] = abs(v[1]) + 0.5               # +y: anterior in the model frame
        view_dir = v
    view_dir = np.asarray(view_dir, float) / np.linalg.norm(view_dir)
    T_model_cam = look_at(centre + view_dir * distance_mm, centre, np.array([0.0, 0.0, 1.0]))
    T_cam_model = invert_T(T_model_cam)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    rays_cam = intr.pixel_rays()
    d = rays_cam @ T_model_cam[:3, :3].T
    o = np.broadcast_to(T_model_cam[:3, 3], d.shape)
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).astype(np.float32)))["t_hit"].numpy()
    ok = np.isfinite(hit)
    z = hit[ok].astype(np.float64) + rng.normal(0, noise_sigma_mm, ok.sum())
    pts = rays_cam[ok] * z[:, None]
    n_out = int(round(outlier_fraction / max(1e-9, 1 - outlier_fraction) * len(pts)))
    if n_out:
        # leaks: pixels next to the bone silhouette, at tissue depth a few mm to cm off the bone
        ys, xs = np.nonzero(ok)
        pick = rng.integers(0, len(xs), n_out)
        du = rng.normal(0, 6, (n_out, 2))
        uv = np.stack([xs[pick] + du[:, 0], ys[pick] + du[:, 1]], 1)
        zz = z[pick] + rng.uniform(-15, 25, n_out)
        rays = np.stack([(uv[:, 0] - intr.ppx) / intr.fx, (uv[:, 1] - intr.ppy) / intr.fy, np.ones(n_out)], 1)
        pts = np.concatenate([pts, rays * zz[:, None]])
    area_frac = float(ok.sum()) / max(1, ok.size)
    return BoneView(pts, T_cam_model, area_frac, outlier_fraction)
