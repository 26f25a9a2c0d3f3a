"""6D poses on BOP images with the project's pipeline: instance mask -> points from the depth
image -> ``register`` against the object's model; and, as the named baseline on the same masks,
Open3D's FPFH features + RANSAC + point-to-plane ICP.

Masks come from the ground truth (``oracle_masks``: the objects rendered at their true poses,
front-most per pixel and not behind the measured depth by more than 15 mm, as BOP's visible
masks) or from a segmentation network (:mod:`.synthetic`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from .dataset import BopDataset, BopImage
from .results import Estimate

# LM-O depth is a Kinect v1's, at 0.4-1.5 m: a few mm of noise, so looser than the bone defaults
BOP_VOXEL_MM = 4.0
BOP_INLIER_MM = 6.0
MIN_MASK_POINTS = 60


@dataclass
class ObjectModel:
    """An object's mesh, prepared once: raycaster and bounding box (rendering), the mesh itself."""

    obj_id: int
    mesh: object
    raycaster: object
    bbox: np.ndarray


def load_models(ds: BopDataset, obj_ids) -> dict[int, ObjectModel]:
    import trimesh

    from ..registration.model import mesh_raycaster

    out = {}
    for oid in sorted(set(obj_ids)):
        mesh = ds.mesh(oid)
        out[oid] = ObjectModel(oid, mesh, mesh_raycaster(mesh.vertices, mesh.faces),
                               trimesh.bounds.corners(mesh.bounds))
    return out


def render_depth(model: ObjectModel, T_cam_model: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(H,W) z-depth (mm, 0 = background) of the posed model."""
    from ..registration.model import model_depth

    return model_depth(model.raycaster, T_cam_model, intr, model.bbox)


def oracle_masks(img: BopImage, models: dict[int, ObjectModel], depth_mm: np.ndarray | None,
                 delta_mm: float = 15.0) -> dict[int, np.ndarray]:
    """{obj_id: (H,W) bool visible mask} of the annotated instances (one per object id here; the
    first when an object has several): front-most among the rendered ground-truth objects, and
    not behind the measured depth by more than ``delta_mm`` (occluders without a model)."""
    intr = img.intrinsics
    depths = [render_depth(models[g.obj_id], g.T_cam_model, intr) if g.obj_id in models else None for g in img.gt]
    stack = np.stack([np.where(d > 0, d, np.inf) if d is not None else np.full((intr.height, intr.width), np.inf)
                      for d in depths]) if depths else np.full((1, intr.height, intr.width), np.inf)
    front = np.argmin(stack, axis=0)
    zmin = np.min(stack, axis=0)
    out = {}
    for j, g in enumerate(img.gt):
        if depths[j] is None or g.obj_id in out:
            continue
        m = (front == j) & np.isfinite(zmin)
        if depth_mm is not None:
            m &= (depth_mm == 0) | (zmin - depth_mm <= delta_mm)
        out[g.obj_id] = m
    return out


def mask_points(depth_mm: np.ndarray, mask: np.ndarray, intr: Intrinsics, erode_px: int = 1) -> np.ndarray:
    """(N,3) camera-frame points (mm) of the mask's pixels with a depth; the mask is eroded by
    ``erode_px`` first (its border mixes object and background depths)."""
    import cv2

    m = mask.astype(np.uint8)
    if erode_px:
        m = cv2.erode(m, np.ones((2 * erode_px + 1,) * 2, np.uint8))
    return intr.backproject(depth_mm)[(m > 0) & (depth_mm > 0)]


def registration_params():
    """``register``'s parameters for BOP objects and a Kinect-class sensor."""
    from ..registration import RegistrationParams

    return RegistrationParams(voxel_mm=BOP_VOXEL_MM, model_spacing_mm=BOP_VOXEL_MM, inlier_threshold_mm=BOP_INLIER_MM,
                              sensor_sigma_mm=3.0, band_mm=(20.0, 80.0), min_points=MIN_MASK_POINTS)


def prepare_registration(models: dict[int, ObjectModel], method: str) -> float:
    """Build each model's search structures once (``kneenav``: pair table and trees;
    ``fpfh-ransac``: model features), offline, as BOP's timing rule excludes model
    preprocessing; returns the seconds spent."""
    from ..registration import prepare_model

    t0 = time.perf_counter()
    for m in models.values():
        if method == "kneenav":
            prepare_model(m.mesh, registration_params())
        else:
            fpfh_model(m)
    return time.perf_counter() - t0


def register_kneenav(points: np.ndarray, model: ObjectModel, depth_mm: np.ndarray, intr: Intrinsics):
    """(T_cam_model, score) by the project's ``register`` (2 point+normal sets, robust ICP, depth
    refinement); score = depth-confirmed share of the visible model x support."""
    from ..pointcloud import clean_cloud
    from ..registration import register
    from ..registration.confidence import ConfidenceParams

    pts, normals = clean_cloud(points, normal_radius_mm=3 * BOP_VOXEL_MM)
    prm = registration_params()
    # BOP scores every pose, accepted or not: the rival margin (a success decision) would only cost
    # time (LM-O image 3: AR 0.727 either way, 8.6-9.3 s an image with it against 5.2-5.4 s)
    conf = ConfidenceParams(inlier_threshold_mm=BOP_INLIER_MM, tol_mm=6.0, sensor_sigma_mm=1.0,
                            max_rival_ratio=float("inf"))
    reg = register(pts, model.mesh, scene_normals=normals, params=prm, depth_mm=depth_mm, intrinsics=intr,
                   confidence=conf)
    ev = reg.evidence
    score = float(reg.inlier_ratio * (ev.consistent_ratio if ev is not None else 1.0))
    return reg.T_scene_model, score


def _fpfh_prepare(pc, voxel: float):
    import open3d as o3d

    reg = o3d.pipelines.registration
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    return pc, reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))


_FPFH_MODELS: dict[str, tuple] = {}


def fpfh_model(model: ObjectModel, seed: int = 0):
    """The baseline's model side (20000 surface samples, downsampled, FPFH), once per object."""
    import hashlib

    import open3d as o3d

    key = hashlib.sha1(np.ascontiguousarray(model.mesh.vertices, np.float64).tobytes()).hexdigest()
    if key not in _FPFH_MODELS:
        o3d.utility.random.seed(seed)
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(model.mesh.vertices, float)),
                                         o3d.utility.Vector3iVector(np.asarray(model.mesh.faces, np.int32)))
        _FPFH_MODELS[key] = _fpfh_prepare(mesh.sample_points_uniformly(20000), BOP_VOXEL_MM)
    return _FPFH_MODELS[key]


def register_fpfh_ransac(points: np.ndarray, model: ObjectModel, seed: int = 0):
    """(T_cam_model, score) by Open3D: FPFH on voxel-downsampled model samples and scene points,
    RANSAC on feature matches (edge-length and distance checkers), point-to-plane ICP; score =
    the ICP fitness (inlier share of the scene points)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    voxel = BOP_VOXEL_MM
    src, f_src = fpfh_model(model, seed)
    o3d.utility.random.seed(seed)
    dst, f_dst = _fpfh_prepare(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)), voxel)
    dst.orient_normals_towards_camera_location(np.zeros(3))
    result = reg.registration_ransac_based_on_feature_matching(
        src, dst, f_src, f_dst, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    icp = reg.registration_icp(src, dst, 1.5 * voxel, result.transformation,
                               reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=50))
    return np.asarray(icp.transformation), float(icp.fitness)


METHODS = {"kneenav": "register (2 point+normal sets + robust ICP + depth refinement)",
           "fpfh-ransac": "Open3D FPFH + RANSAC + point-to-plane ICP"}


def estimate_image(img: BopImage, masks: dict[int, np.ndarray], models: dict[int, ObjectModel], method: str,
                   extra_seconds: float = 0.0) -> list[Estimate]:
    """One estimate per object with a usable mask; ``time`` = the image's total (plus
    ``extra_seconds``, e.g. the segmentation network's share)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    depth = img.depth_mm()
    if depth is None:
        return []
    intr = img.intrinsics
    t0 = time.perf_counter()
    out = []
    for oid, mask in sorted(masks.items()):
        if oid not in models:
            continue
        pts = mask_points(depth, mask, intr)
        if len(pts) < MIN_MASK_POINTS:
            continue
        if method == "kneenav":
            T, score = register_kneenav(pts, models[oid], depth, intr)
        else:
            T, score = register_fpfh_ransac(pts, models[oid])
        out.append(Estimate(img.scene_id, img.im_id, oid, score, T))
    seconds = time.perf_counter() - t0 + extra_seconds
    for e in out:
        e.time_s = seconds
    return out
