"""Is a registration right? Evidence that separates correct from wrong poses under segmentation leaks.

The thesis accepts a pose when >= 80 % of the scene points lie within 2 mm of the posed model. Leaks
(tissue, cartilage, tools at the mask border) lower that ratio on correct poses, and a small smooth
patch keeps it high on wrong ones. The test here asks what the depth image says about the posed
model, not only what the segmented points say:

* **free space**: the posed model is ray-cast from the camera through the depth image's pixels. Where the sensor measured a depth *farther* than the model surface by more than the
  tolerance, it saw through the place where the pose puts bone: a violation. Nearer measurements
  are occlusions (tissue, tools, hands) and prove nothing. ``violation_ratio`` = violations /
  pixels with a measurement.
* **support**: the fraction of scene points within the inlier threshold of the posed model (the
  thesis's ratio), with a floor low enough for 40 % leaks.

The comparison uses the median of the valid depths in a 5x5 window around each pixel (which also
bridges the holes of a depth image aligned to a larger color grid), with a tolerance at depth z of
``tol_mm + k_sigma sigma(z) / 3`` (the D435-like per-pixel noise sigma(z) = sensor_sigma_mm
(z / 400 mm)^2, about a third of it after the median). A correct pose must also be confirmed by the
depth image on part of its visible surface (``consistent_ratio``), so that a pose hidden behind
everything (all occluded, nothing violated) is not accepted. Without a depth image, the scene points themselves are rasterized into a virtual
camera (evidence then covers only the segmented footprint, and is noisier: its violation limit is
``max_violation_ratio_cloud_only``). Thresholds are calibrated by
``kneenav bench confidence`` (benchmarks/RESULTS.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..pointcloud import depth_at


@dataclass(frozen=True)
class ConfidenceParams:
    """Thresholds of the test; the defaults are the ones `kneenav bench confidence` calibrated
    (benchmarks/RESULTS.md), also in assets_config/registration.yaml."""

    min_support: float = 0.4              # scene points within inlier_threshold_mm of the model
    max_violation_ratio: float = 0.01     # model pixels the depth image sees through
    max_violation_ratio_cloud_only: float = 0.05  # the same without a depth image (sparse, noisier evidence)
    min_tested_pixels: int = 50           # fewer: not enough evidence to accept
    min_consistent_ratio: float = 0.2     # model pixels whose measured depth agrees (not all occluded)
    silhouette_margin_px: int = 2         # model pixels this close to its silhouette are not tested
    max_incidence_deg: float = 70.0       # nor where the model is seen obliquely (depth changes fast there)
    tol_mm: float = 1.5
    k_sigma: float = 2.0
    sensor_sigma_mm: float = 1.0          # per-pixel depth noise at 400 mm (before the 5x5 median)
    inlier_threshold_mm: float = 2.0
    # the margin to the strongest distinct rival (:mod:`.rivals`); inf turns the check off
    max_rival_ratio: float = 0.9          # a rival with this share of the pose's confirmed pixels: ambiguous
    distinct_deg: float = 3.0             # a rival differs by more than this rotation ...
    distinct_mm: float = 3.0              # ... or translation at the cloud's centroid
    rival_perturb_deg: float = 10.0       # rival starts: the pose turned by this and by 180 deg
    max_motion_deg: float = 20.0          # tracking: rivals farther than this from the previous frame's pose ...
    max_motion_mm: float = 30.0           # ... (a hand-held camera at 10 fps) do not compete


@dataclass
class PoseEvidence:
    support: float            # thesis inlier ratio: scene points within the threshold of the model
    violation_ratio: float    # tested model pixels seen through by the sensor
    consistent_ratio: float   # tested model pixels whose measured depth agrees with the model
    occluded_ratio: float     # tested model pixels with something nearer in front
    tested_pixels: int
    accepted: bool
    reason: str = ""
    residual_mm: float = float("nan")   # median |measured - model| depth where they are within 10 mm
    rival_ratio: float = float("nan")   # strongest distinct rival's confirmed pixels / this pose's (.rivals)
    rival: str = ""                     # how that rival was found, and how far it lies


def virtual_camera(points_mm: np.ndarray, pixel_mm: float = 1.5) -> Intrinsics:
    """A pinhole camera at the origin (looking down +z) whose pixels are about ``pixel_mm`` wide at
    the points' median depth and whose image holds all of them (for clouds without a depth image)."""
    p = np.asarray(points_mm, float)
    p = p[p[:, 2] > 0.1 * np.median(p[:, 2])]      # points near z = 0 would need an unbounded image
    z = float(np.median(p[:, 2]))
    f = z / pixel_mm
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    half_w = int(np.ceil(f * np.abs(x).max())) + 8
    half_h = int(np.ceil(f * np.abs(y).max())) + 8
    return Intrinsics(2 * half_w + 1, 2 * half_h + 1, f, f, float(half_w), float(half_h))


def rasterize_depth(points_mm: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(H,W) float32 z-buffer (mm; 0 = nothing) of camera-frame points, nearest point per pixel."""
    p = np.asarray(points_mm, float)
    p = p[p[:, 2] > 1.0]
    uv = np.round(intr.project(p)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
    flat = uv[ok, 1] * intr.width + uv[ok, 0]
    buf = np.full(intr.width * intr.height, np.inf)
    np.minimum.at(buf, flat, p[ok, 2])
    buf[~np.isfinite(buf)] = 0.0
    return buf.reshape(intr.height, intr.width).astype(np.float32)


def mesh_raycaster(vertices: np.ndarray, faces: np.ndarray):
    """An Open3D RaycastingScene of a mesh (model frame, mm); build once per mesh."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    return scene


def model_depth(raycaster, T_cam_model: np.ndarray, intr: Intrinsics, bbox_model: np.ndarray,
                max_incidence_deg: float = 90.0) -> np.ndarray:
    """(H,W) z-depth (mm; 0 = no model) of the posed model seen from the camera: rays through the
    pixels of the model's projected bounding box cast on the mesh. ``bbox_model``: (8,3) corners.
    Pixels where the surface is seen more obliquely than ``max_incidence_deg`` are left 0."""
    import open3d as o3d

    H, W = intr.height, intr.width
    out = np.zeros((H, W), np.float32)
    c = bbox_model @ T_cam_model[:3, :3].T + T_cam_model[:3, 3]
    if (c[:, 2] <= 1.0).any():
        c = c[c[:, 2] > 1.0]
        if not len(c):
            return out
        u0, v0, u1, v1 = 0, 0, W - 1, H - 1
    else:
        uv = intr.project(c)
        u0, v0 = np.maximum(np.floor(uv.min(0)).astype(int), 0)
        u1, v1 = np.minimum(np.ceil(uv.max(0)).astype(int), [W - 1, H - 1])
    if u1 < u0 or v1 < v0:
        return out
    u, v = np.meshgrid(np.arange(u0, u1 + 1, dtype=np.float64), np.arange(v0, v1 + 1, dtype=np.float64))
    rays = np.stack([(u - intr.ppx) / intr.fx, (v - intr.ppy) / intr.fy, np.ones_like(u)], -1)
    T_model_cam = np.linalg.inv(T_cam_model)
    d = rays @ T_model_cam[:3, :3].T
    o = np.broadcast_to(T_model_cam[:3, 3], d.shape)
    hit = raycaster.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).astype(np.float32)))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    if max_incidence_deg < 90.0:
        n = hit["primitive_normals"].numpy()
        cos = np.abs(np.einsum("...i,...i->...", n, d)) / np.linalg.norm(d, axis=-1)
        ok &= cos >= np.cos(np.radians(max_incidence_deg))
    out[v0:v1 + 1, u0:u1 + 1] = np.where(ok, t, 0.0)    # rays have z = 1: t is the depth
    return out


def pose_evidence(T_cam_model: np.ndarray, scene_points_mm: np.ndarray, raycaster, bbox_model: np.ndarray,
                  model_tree, *, depth_mm: np.ndarray | None = None, intr: Intrinsics | None = None,
                  params: ConfidenceParams = ConfidenceParams()) -> PoseEvidence:
    """The evidence for one pose and the decision. ``raycaster``: :func:`mesh_raycaster` of the
    model, ``bbox_model`` its (8,3) bounding-box corners, ``model_tree`` a cKDTree on dense surface
    samples (for the support); ``depth_mm``+``intr``: the frame's depth aligned to ``intr``."""
    pts = np.asarray(scene_points_mm, float)
    inv = np.linalg.inv(T_cam_model)
    d, _ = model_tree.query(pts @ inv[:3, :3].T + inv[:3, 3])
    support = float((d <= params.inlier_threshold_mm).mean()) if len(pts) else 0.0
    limit = params.max_violation_ratio
    if depth_mm is None or intr is None:
        if not len(pts) or np.median(pts[:, 2]) <= 1.0:
            return PoseEvidence(support, 1.0, 0.0, 0.0, 0, False,
                                reason="the cloud is not in front of the camera (median z <= 1 mm): "
                                       "camera-frame points are needed for free-space evidence")
        intr = virtual_camera(pts)
        depth_mm = rasterize_depth(pts, intr)
        limit = params.max_violation_ratio_cloud_only
    zm = model_depth(raycaster, T_cam_model, intr, bbox_model, params.max_incidence_deg)
    if params.silhouette_margin_px:
        # the silhouette is where a sub-degree error or a flying pixel flips foreground to background
        import cv2

        k = 2 * params.silhouette_margin_px + 1
        zm = np.where(cv2.erode((zm > 0).astype(np.uint8), np.ones((k, k), np.uint8)) > 0, zm, 0)
    # the median of the valid depths in a 5x5 window: it cuts the per-pixel noise about 3x, and
    # it fills the holes of a depth image aligned to a larger color grid
    z, meas = _model_and_measured(zm, depth_mm)
    tested = np.isfinite(meas)
    z, meas = z[tested], meas[tested]
    tol = params.tol_mm + params.k_sigma * params.sensor_sigma_mm / 3.0 * (z / 400.0) ** 2
    n = int(tested.sum())
    viol = int((meas > z + tol).sum())
    occl = int((meas < z - tol).sum())
    ratio = viol / n if n else 1.0
    near = np.abs(meas - z) <= 10.0
    ev = PoseEvidence(support, ratio, (n - viol - occl) / n if n else 0.0, occl / n if n else 0.0, n, False,
                      residual_mm=float(np.median(np.abs(meas - z)[near])) if near.any() else float("nan"))
    if n < params.min_tested_pixels:
        ev.reason = f"{n} model pixels with a depth measurement, fewer than {params.min_tested_pixels}"
    elif support < params.min_support:
        ev.reason = f"support {support:.2f} below {params.min_support}"
    elif ev.consistent_ratio < params.min_consistent_ratio:
        ev.reason = (f"the depth image confirms {ev.consistent_ratio:.0%} of the posed model's visible surface "
                     f"(at least {params.min_consistent_ratio:.0%} needed)")
    elif ratio > limit:
        ev.reason = f"the sensor sees through {ratio:.1%} of the posed model (limit {limit:.1%})"
    else:
        ev.accepted = True
    return ev


def _model_and_measured(zm: np.ndarray, depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(model depth, measured depth: 5x5 median of the valid depths, NaN without any) at every
    pixel the posed model covers."""
    v, u = np.nonzero(zm > 0)
    return zm[v, u].astype(float), depth_at(depth_mm, np.stack([u, v], axis=1).astype(float))


def depth_support_points(T_cam_model: np.ndarray, raycaster, bbox_model: np.ndarray, depth_mm: np.ndarray,
                         intr: Intrinsics, *, delta_mm: float = 4.0, margin_px: int = 3,
                         max_incidence_deg: float = 70.0) -> np.ndarray:
    """(N,3) camera-frame points of the depth image that lie on the posed model's visible surface
    (within ``delta_mm`` of it, away from its silhouette and grazing parts): the bone the sensor
    sees beyond the segmentation mask, for a refinement that the mask's extent does not limit."""
    import cv2

    zm = model_depth(raycaster, T_cam_model, intr, bbox_model, max_incidence_deg)
    if margin_px:
        k = 2 * margin_px + 1
        zm = np.where(cv2.erode((zm > 0).astype(np.uint8), np.ones((k, k), np.uint8)) > 0, zm, 0)
    v, u = np.nonzero(zm > 0)
    z = depth_at(depth_mm, np.stack([u, v], axis=1).astype(float))
    ok = np.isfinite(z) & (np.abs(z - zm[v, u]) <= delta_mm)
    u, v, z = u[ok], v[ok], z[ok]
    return np.stack([(u - intr.ppx) / intr.fx * z, (v - intr.ppy) / intr.fy * z, z], axis=1)
