"""Synthetic bone views for registration tests and benchmarks: the camera-visible part of a posed
mesh, measured by the simulated D435 (``sensor.D435.measure_depth``: correlated disparity noise,
the device's flatness and scale errors, imager shadow, edge losses; ``model: ideal`` for the first
round's independent noise), with segmentation-leak outliers (mm, camera frame)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..params import SensorParams
from ..lib.camera import Intrinsics, invert_T, look_at, make_T
from .sensor import D435


def view_sensor(intr: Intrinsics, model: str = "d435") -> D435:
    """The simulated D435 of the views: its depth camera is ``intr`` (the views have no color
    camera: color = depth, identity extrinsic), its other parameters the simulate.yaml defaults."""
    return D435(intr, intr, 30, make_T(), SensorParams(model=model))


def _measured_depth(sensor: D435, z_true_mm: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator,
                    device_seed: int | None, subsurface_mm: np.ndarray | None = None) -> np.ndarray:
    """(H,W) float64 depth in mm (0 = no return) of the true z-depth image through ``sensor``, in
    the 1 mm units of a D435 recording, with the errors of the device ``device_seed``."""
    raw = sensor.measure_depth(z_true_mm, cos_incidence, np.zeros(z_true_mm.shape, bool), rng,
                               device=sensor.device(device_seed), subsurface_mm=subsurface_mm)
    return raw.astype(np.float64)


@dataclass
class BoneView:
    points_mm: np.ndarray     # (N,3) camera frame
    T_cam_model: np.ndarray   # ground truth
    visible_fraction: float   # visible surface area / total (approximate, by sample count)
    outlier_fraction: float


def _cast(vertices, faces, rng, intr: Intrinsics, distance_mm: float, view_dir, target_mm):
    """(pixel rays with z = 1 (H,W,3), ray hit depth (H,W; inf = miss), |cos| of the incidence
    angle (H,W), T_cam_model) of a camera
    ``distance_mm`` from ``target_mm`` (default the centroid) along ``view_dir`` (model frame;
    random in the front hemisphere by default), looking at it."""
    import open3d as o3d

    centre = vertices.mean(axis=0) if target_mm is None else np.asarray(target_mm, float)
    if view_dir is None:
        v = rng.normal(size=3)
        v[1] = abs(v[1]) + 0.5               # +y: anterior in the model frame
        view_dir = v
    view_dir = np.asarray(view_dir, float) / np.linalg.norm(view_dir)
    T_model_cam = look_at(centre + view_dir * distance_mm, centre, np.array([0.0, 0.0, 1.0]))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    rays = intr.pixel_rays()
    d = rays @ T_model_cam[:3, :3].T
    o = np.broadcast_to(T_model_cam[:3, 3], d.shape)
    ans = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).astype(np.float32)))
    hit = ans["t_hit"].numpy()
    n = ans["primitive_normals"].numpy()
    cos = np.abs(np.einsum("...i,...i->...", n, d)) / np.linalg.norm(d, axis=-1)
    return rays, hit, np.where(np.isfinite(hit), cos, 1.0), invert_T(T_model_cam)


def render_view(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, *, distance_mm: float = 400.0,
                intr: Intrinsics | None = None, sensor_model: str = "d435", outlier_fraction: float = 0.2,
                view_dir: np.ndarray | None = None, target_mm: np.ndarray | None = None,
                device_seed: int | None = None) -> BoneView:
    """Ray-cast the mesh from a camera ``distance_mm`` from its centroid, along ``view_dir`` (model
    frame; random in the front hemisphere by default) toward ``target_mm`` (default the centroid),
    measure the hits with the simulated D435 (``sensor_model``: d435 | ideal; the device's own
    errors drawn from ``rng`` unless ``device_seed`` is given) and add ``outlier_fraction`` leak
    points (a band of tissue around the bone). Default camera: 424x240, 87 deg (the D435's depth
    field of view at the demo's depth resolution)."""
    intr = intr or Intrinsics.from_hfov(424, 240, 87)
    rays_cam, hit, cos, T_cam_model = _cast(vertices, faces, rng, intr, distance_mm, view_dir, target_mm)
    if device_seed is None:
        device_seed = int(rng.integers(1 << 31))
    depth = _measured_depth(view_sensor(intr, sensor_model), np.where(np.isfinite(hit), hit, 0.0), cos, rng,
                            device_seed)
    ok = depth > 0
    z = depth[ok]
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
    area_frac = float(np.isfinite(hit).sum()) / max(1, hit.size)
    return BoneView(pts, T_cam_model, area_frac, outlier_fraction)


@dataclass
class DepthView:
    """A segmented bone cloud with the full depth image it came from (camera frame, mm)."""

    points_mm: np.ndarray     # (N,3) segmented points: bone patch + leaks
    depth_mm: np.ndarray      # (H,W) float32 depth image, 0 = no return
    intr: Intrinsics
    T_cam_model: np.ndarray   # ground truth
    leak_fraction: float
    patch_radius_mm: float    # radius of the segmented bone patch (inf: all visible bone)


def render_depth_view(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, *,
                      distance_mm: float = 400.0, intr: Intrinsics | None = None, leak_fraction: float = 0.2,
                      patch_radius_mm: float = np.inf, view_dir: np.ndarray | None = None,
                      target_mm: np.ndarray | None = None, sensor_model: str = "d435",
                      device_seed: int | None = None, max_occluded: float = 0.4) -> DepthView:
    """A surgical-like depth frame around a posed bone, and its segmented cloud.

    The scene (true z-depth): the bone; a collar of soft tissue 4-20 px wide around the bone's
    silhouette at the silhouette's depth -15 to +10 mm; behind that, the rest of the leg and the
    drapes 60-150 mm farther than the bone; a blob of tissue over up to ``max_occluded`` of the
    bone, 5-30 mm in front of it. Measured by the simulated D435 (``sensor_model``; the device's
    own errors drawn from ``rng`` unless ``device_seed`` is given; tissue reads
    ``tissue_depth_bias_mm`` too far), plus 3 % missing returns. The segmentation: the visible bone
    within ``patch_radius_mm`` of a random visible bone point (a partial mask) plus
    ``leak_fraction`` of points taken from the tissue collar's pixels.
    """
    import cv2

    intr = intr or Intrinsics.from_hfov(424, 240, 87)
    sensor = view_sensor(intr, sensor_model)
    rays, hit, cos, T_cam_model = _cast(vertices, faces, rng, intr, distance_mm, view_dir, target_mm)
    bone = np.isfinite(hit)
    z_true = np.where(bone, hit, 0.0)
    scene_z = z_true.copy()
    # tissue collar: dilation rings of the silhouette, at the depth of the nearest bone pixel
    width = int(rng.integers(4, 21))
    ring = cv2.dilate(bone.astype(np.uint8), np.ones((2 * width + 1, 2 * width + 1), np.uint8)).astype(bool) & ~bone
    ys, xs = np.nonzero(bone)
    from scipy.spatial import cKDTree

    _, nn = cKDTree(np.stack([ys, xs], 1)).query(np.stack(np.nonzero(ring), 1))
    z_edge = z_true[ys[nn], xs[nn]]
    offset = rng.uniform(-15, 10) + rng.normal(0, 3, len(nn))
    scene_z[ring] = z_edge + offset
    back = ~bone & ~ring
    z_back = float(np.median(z_true[bone])) + rng.uniform(60, 150) if bone.any() else distance_mm + 100
    scene_z[back] = z_back + rng.normal(0, 5, back.sum())
    # tissue over the bone (flaps, fat, a retractor's shadowless edge): a blob covering up to
    # ``max_occluded`` of the bone's pixels, 5-30 mm in front of it; the segmentation excludes it
    covered = np.zeros_like(bone)
    if bone.any() and max_occluded > 0:
        by, bx = np.nonzero(bone)
        k = int(rng.integers(len(by)))
        dist = np.hypot(by - by[k], bx - bx[k])
        target = rng.uniform(0, max_occluded) * len(by)
        near = dist <= np.quantile(dist, min(1.0, target / len(by)))
        covered[by[near], bx[near]] = target >= 1
        scene_z[covered] = z_true[covered] - rng.uniform(5, 30)
    tissue = ~bone | covered
    if device_seed is None:
        device_seed = int(rng.integers(1 << 31))
    depth = _measured_depth(sensor, scene_z, np.where(tissue, 1.0, cos), rng, device_seed,
                            subsurface_mm=np.where(tissue, sensor.params.tissue_depth_bias_mm, 0.0))
    # a few missing returns, as a real sensor has
    depth[rng.random(depth.shape) < 0.03] = 0.0
    pts_img = rays * depth[..., None]
    # segmentation: a patch of the visible bone plus leaks from the collar
    seg = bone & ~covered & (depth > 0)
    if np.isfinite(patch_radius_mm) and seg.any():
        sy, sx = np.nonzero(seg)
        k = int(rng.integers(len(sy)))
        c = pts_img[sy[k], sx[k]]
        seg &= np.linalg.norm(pts_img - c, axis=-1) <= patch_radius_mm
    bone_pts = pts_img[seg]
    n_leak = int(round(leak_fraction / max(1e-9, 1 - leak_fraction) * len(bone_pts)))
    ring_valid = ring & (depth > 0)
    if n_leak and ring_valid.any():
        # leaks sit at the mask border: the collar pixels nearest the segmented patch
        ry, rx = np.nonzero(ring_valid)
        sy, sx = np.nonzero(seg) if seg.any() else np.nonzero(bone)
        dist, _ = cKDTree(np.stack([sy, sx], 1)).query(np.stack([ry, rx], 1))
        order = np.argsort(dist)[: min(len(ry), n_leak)]
        leaks = pts_img[ry[order], rx[order]]
        points = np.concatenate([bone_pts, leaks])
    else:
        points = bone_pts
    return DepthView(points, depth.astype(np.float32), intr, T_cam_model, leak_fraction, float(patch_radius_mm))
