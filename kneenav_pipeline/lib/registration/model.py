"""The model side of registration: surface samples, the hashed pair table, the mesh's ray-casting
scene (exact point-to-mesh distances, rendered depth), built once per mesh and parameters.

All in the model frame, mm. :class:`ModelCache` owns the prepared models of a process.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from ..errors import InputError
from . import pairs as P
from .params import RegistrationParams


@dataclass
class PreparedModel:
    """``points``/``normals``: (N,3) samples about ``model_spacing_mm`` apart with outward normals
    (the search and ICP use them); ``table``: their hashed pairs; ``dense_tree``: a cKDTree on 1 mm
    samples (fast approximate distances for hypothesis scoring); ``raycaster``: the mesh's Open3D
    RaycastingScene (exact distances, rendering); ``bbox``: (8,3) bounding-box corners. :attr:`grid` looks up
    ``points`` for ICP and the hypothesis scores."""

    points: np.ndarray
    normals: np.ndarray
    table: P.PairTable
    dense_tree: object
    mesh: object
    raycaster: object
    bbox: np.ndarray
    _grid: object = None
    _views: OrderedDict = field(default_factory=OrderedDict)

    @property
    def grid(self):
        """The nearest of ``points`` to any model-frame point (:class:`.icp.NearestSampleGrid`), built
        on first use. ICP pairs the scene with these samples, as Open3D's ICP on them did: on 1 mm
        samples, fewer correct poses passed the test on a 10 fps femur sequence (26 of 40 against 27)."""
        if self._grid is None:
            from scipy.spatial import cKDTree

            from .icp import NearestSampleGrid

            self._grid = NearestSampleGrid(self.points, self.normals, cKDTree(self.points))
        return self._grid

    def view(self, T_cam_model: np.ndarray, intr: Intrinsics, max_incidence_deg: float) -> "ModelView":
        """:func:`render_model` of the mesh with normals, the last few renderings kept: a candidate
        pose is rendered by the depth refinement that starts from it and again by its judge. The
        view is shared: read it, do not change it."""
        key = (np.asarray(T_cam_model, float).tobytes(), intr, float(max_incidence_deg))
        view = self._views.get(key)
        if view is None:
            view = render_model(self.raycaster, T_cam_model, intr, self.bbox, max_incidence_deg, with_normals=True)
            self._views[key] = view
            if len(self._views) > 4:
                self._views.popitem(last=False)
        return view

    def surface_distance_mm(self, T_scene_model: np.ndarray, scene_points_mm: np.ndarray) -> np.ndarray:
        """(N,) exact distance (mm) of each scene point (camera frame) to the posed mesh surface."""
        return surface_distance_mm(self.raycaster, T_scene_model, scene_points_mm)

    def inlier_stats(self, T_scene_model: np.ndarray, scene_points_mm: np.ndarray,
                     threshold_mm: float) -> tuple[float, float]:
        """(inlier ratio, RMSE of the inliers in mm): scene points within ``threshold_mm`` of the
        posed surface, by the exact point-to-mesh distance (RMSE inf without inliers)."""
        d = self.surface_distance_mm(T_scene_model, scene_points_mm)
        inl = d <= threshold_mm
        if not len(d):
            return 0.0, float("inf")
        return float(inl.mean()), float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")


def as_mesh(model_mesh):
    """A trimesh.Trimesh from a mesh or a mesh file path (mm)."""
    import trimesh

    if isinstance(model_mesh, trimesh.Trimesh):
        return model_mesh
    path = Path(model_mesh)
    if not path.is_file():
        raise InputError(f"model mesh {path} does not exist")
    return trimesh.load(path, force="mesh")


def sample_surface(mesh, spacing_mm: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(points, outward face normals), (N,3) each, about ``spacing_mm`` apart over the surface
    (dense random samples thinned on a voxel grid)."""
    import trimesh

    n = int(np.clip(4 * mesh.area / (spacing_mm ** 2), 2000, 400_000))
    pts, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    cell = np.floor(np.asarray(pts) / spacing_mm).astype(np.int64)
    _, first = np.unique(cell, axis=0, return_index=True)
    first = np.sort(first)
    return np.asarray(pts, float)[first], np.asarray(mesh.face_normals[faces[first]], float)


def surface_distance_mm(raycaster, T_scene_model: np.ndarray, scene_points_mm: np.ndarray) -> np.ndarray:
    """(N,) exact distance (mm) of each scene point (camera frame) to the surface of the mesh of
    ``raycaster`` (:func:`mesh_raycaster`) posed by ``T_scene_model``."""
    import open3d as o3d

    inv = np.linalg.inv(T_scene_model)
    local = np.asarray(scene_points_mm, float).reshape(-1, 3) @ inv[:3, :3].T + inv[:3, 3]
    if not len(local):
        return np.zeros(0)
    return raycaster.compute_distance(o3d.core.Tensor(local.astype(np.float32))).numpy().astype(float)


def mesh_raycaster(vertices: np.ndarray, faces: np.ndarray):
    """An Open3D RaycastingScene of a mesh (model frame, mm); build once per mesh. Open3D builds
    the scene on its first cast; that cast is done here, so that threads sharing the scene only
    read it."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, 0, 0, 0, 1]], np.float32)))
    return scene


def bbox_corners(mesh) -> np.ndarray:
    """(8,3) corners of a mesh's axis-aligned bounding box (its frame)."""
    b = np.asarray(mesh.bounds, float)
    return np.array([[x, y, z] for x in b[:, 0] for y in b[:, 1] for z in b[:, 2]])


def cast_pixels(raycaster, T_cam_model: np.ndarray, intr: Intrinsics, u: np.ndarray, v: np.ndarray):
    """(Open3D hit dict, rays in the model frame) of the rays through pixels ``u, v`` (px, any
    shape) cast on the posed model; the rays have camera z = 1, so ``t_hit`` is the z-depth (mm)."""
    import open3d as o3d

    rays = np.stack([(u - intr.ppx) / intr.fx, (v - intr.ppy) / intr.fy, np.ones_like(u)], -1)
    T_model_cam = np.linalg.inv(T_cam_model)
    d = rays @ T_model_cam[:3, :3].T
    o = np.broadcast_to(T_model_cam[:3, 3], d.shape)
    return raycaster.cast_rays(o3d.core.Tensor(np.concatenate([o, d], -1).astype(np.float32))), d


def pixel_depths(raycaster, T_cam_model: np.ndarray, intr: Intrinsics, uv: np.ndarray) -> np.ndarray:
    """(n,) z-depth (mm) of the posed model's first surface along the rays through (n,2) pixels
    ``uv``; NaN where a ray misses it."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if not len(uv):
        return np.zeros(0)
    t = cast_pixels(raycaster, T_cam_model, intr, uv[:, 0], uv[:, 1])[0]["t_hit"].numpy().astype(float)
    return np.where(np.isfinite(t), t, np.nan)


@dataclass
class ModelView:
    """The posed model rendered over its projected bounding box, in an image of ``shape`` (H, W):
    ``box`` (u0, v0, u1, v1) px, inclusive (None: the model projects nowhere in the image);
    ``depth_mm`` (h,w) float32 z-depth of the box's pixels (0: no model there, or seen too
    obliquely); ``normals`` (h,w,3) float32 unit surface normals in the camera frame (0 off the
    model) or None. The rest of the image holds no model."""

    shape: tuple[int, int]
    box: tuple[int, int, int, int] | None
    depth_mm: np.ndarray
    normals: np.ndarray | None = None

    def full(self):
        """(H,W) z-depth (mm; 0 = no model), and with normals the (H,W,3) normals too."""
        H, W = self.shape
        depth = np.zeros((H, W), np.float32)
        normals = None if self.normals is None else np.zeros((H, W, 3), np.float32)
        if self.box is not None:
            u0, v0, u1, v1 = self.box
            depth[v0:v1 + 1, u0:u1 + 1] = self.depth_mm
            if normals is not None:
                normals[v0:v1 + 1, u0:u1 + 1] = self.normals
        return depth if normals is None else (depth, normals)

    def pixels(self, margin_px: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) int arrays (px of the whole image, row-major order) of the model's pixels whose
        (2 margin + 1)^2 neighbourhood is all model: ``np.nonzero`` of the whole depth image eroded
        by that square (cv2's border rule at the image's edges), computed on the box alone."""
        import cv2

        if self.box is None:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        u0, v0, u1, v1 = self.box
        on = self.depth_mm > 0
        if margin_px > 0 and on.any():
            H, W = self.shape
            m = int(margin_px)
            # the box grown by the margin within the image: the pixels outside the box hold no model
            # there either, so each box pixel's window sees what it sees in the whole image
            pu0, pv0 = max(u0 - m, 0), max(v0 - m, 0)
            padded = np.zeros((min(v1 + m, H - 1) - pv0 + 1, min(u1 + m, W - 1) - pu0 + 1), np.uint8)
            padded[v0 - pv0:v1 - pv0 + 1, u0 - pu0:u1 - pu0 + 1] = on
            on = cv2.erode(padded, np.ones((2 * m + 1, 2 * m + 1), np.uint8))[
                v0 - pv0:v1 - pv0 + 1, u0 - pu0:u1 - pu0 + 1] > 0
        v, u = np.nonzero(on)
        return u + u0, v + v0

    def depth_at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(n,) z-depth (mm) at pixels of the box (whole-image px)."""
        u0, v0 = self.box[:2] if self.box else (0, 0)      # no box: no pixels to read
        return self.depth_mm[v - v0, u - u0]

    def normals_at(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(n,3) camera-frame normals at pixels of the box (rendered ``with_normals``)."""
        u0, v0 = self.box[:2] if self.box else (0, 0)
        return self.normals[v - v0, u - u0]


def render_model(raycaster, T_cam_model: np.ndarray, intr: Intrinsics, bbox_model: np.ndarray,
                 max_incidence_deg: float = 90.0, with_normals: bool = False) -> ModelView:
    """The posed model seen from the camera (:class:`ModelView`): rays through the pixels of the
    model's projected bounding box (``bbox_model``: (8,3) corners, model frame, mm) cast on the mesh;
    pixels where the surface is seen more obliquely than ``max_incidence_deg`` are left 0."""
    H, W = intr.height, intr.width
    empty = ModelView((H, W), None, np.zeros((0, 0), np.float32), np.zeros((0, 0, 3), np.float32) if with_normals else None)
    c = bbox_model @ T_cam_model[:3, :3].T + T_cam_model[:3, 3]
    if (c[:, 2] <= 1.0).any():
        c = c[c[:, 2] > 1.0]
        if not len(c):
            return empty
        u0, v0, u1, v1 = 0, 0, W - 1, H - 1
    else:
        uv = intr.project(c)
        u0, v0 = np.maximum(np.floor(uv.min(0)).astype(int), 0)
        u1, v1 = np.minimum(np.ceil(uv.max(0)).astype(int), [W - 1, H - 1])
    if u1 < u0 or v1 < v0:
        return empty
    u, v = np.meshgrid(np.arange(u0, u1 + 1, dtype=np.float64), np.arange(v0, v1 + 1, dtype=np.float64))
    hit, d = cast_pixels(raycaster, T_cam_model, intr, u, v)
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    normals = None
    if max_incidence_deg < 90.0 or with_normals:
        n = hit["primitive_normals"].numpy()
        cos = np.abs(np.einsum("...i,...i->...", n, d)) / np.linalg.norm(d, axis=-1)
        ok &= cos >= np.cos(np.radians(max_incidence_deg))
        if with_normals:        # the mesh's normals are in the model frame
            normals = np.where(ok[..., None], n @ T_cam_model[:3, :3].T, 0.0).astype(np.float32)
    depth = np.where(ok, t, 0.0).astype(np.float32)    # rays have z = 1: t is the depth
    return ModelView((H, W), (int(u0), int(v0), int(u1), int(v1)), depth, normals)


def model_depth(raycaster, T_cam_model: np.ndarray, intr: Intrinsics, bbox_model: np.ndarray,
                max_incidence_deg: float = 90.0, with_normals: bool = False):
    """(H,W) z-depth (mm; 0 = no model) of the posed model seen from the camera
    (:func:`render_model`, whole image). With ``with_normals``: (depth, (H,W,3) unit surface
    normals in the camera frame, 0 off the model)."""
    return render_model(raycaster, T_cam_model, intr, bbox_model, max_incidence_deg, with_normals).full()


def mesh_digest(mesh) -> str:
    """SHA-1 of a mesh's vertices and faces (its identity in the cache)."""
    return hashlib.sha1(np.ascontiguousarray(mesh.vertices, np.float64).tobytes()
                        + np.ascontiguousarray(mesh.faces, np.int64).tobytes()).hexdigest()


class ModelCache:
    """Prepared models by (mesh digest, spacing, band, seed), the oldest dropped past ``capacity``
    (16 holds the 8 objects of a BOP scene, or many sessions' bones)."""

    def __init__(self, capacity: int = 16):
        self.capacity = capacity
        self._models: OrderedDict[tuple, PreparedModel] = OrderedDict()

    def get(self, model_mesh, params: RegistrationParams) -> PreparedModel:
        from scipy.spatial import cKDTree

        mesh = as_mesh(model_mesh)
        key = (mesh_digest(mesh), params.model_spacing_mm, tuple(params.band_mm), params.seed)
        if key not in self._models:
            pts, nrm = sample_surface(mesh, params.model_spacing_mm, params.seed)
            table = P.build_pair_table(pts, nrm, tuple(params.band_mm))
            dense, _ = sample_surface(mesh, 1.0, params.seed + 1)
            if len(self._models) >= self.capacity:
                self._models.popitem(last=False)
            self._models[key] = PreparedModel(pts, nrm, table, cKDTree(dense), mesh,
                                              mesh_raycaster(mesh.vertices, mesh.faces), bbox_corners(mesh))
        return self._models[key]


MODELS = ModelCache()


def prepare_model(model_mesh, params: RegistrationParams = RegistrationParams()) -> PreparedModel:
    """The model side (samples, hashed pair table, dense KD-tree, ray-casting scene), built once per
    mesh and parameters and kept in the process's :data:`MODELS` cache."""
    return MODELS.get(model_mesh, params)
