"""Robust point-to-plane ICP on the model's cached correspondence grid, coarse to fine.

Each iteration pairs every scene point p (posed by the current T_model_scene) with its nearest
model sample q (normal n) within ``max_corr_mm``, and takes the Gauss-Newton step of the Tukey-
weighted point-to-plane residuals r = (p - q) . n: w = (1 - (r/k)^2)^2 for |r| < k, else 0;
the step x = (omega, v) solves (J^T W J) x = -J^T W r with the rows J = [(p - c) x n, n] about
the weighted centroid c, and updates T <- exp(x) T (Rodrigues, rotating about c). This is the
problem Open3D's ``registration_icp`` with ``TransformationEstimationPointToPlane(TukeyLoss(k))``
solves. Here the correspondences come from a grid of nearest samples built once per model
(:class:`NearestSampleGrid`; Open3D builds the target's KD-tree on every call: on the larger
partial views of ``bench registration`` that was most of its 37-44 ms a call, on the stage's
1000-point clouds both take 3-4 ms). The first iterations run on a subset of the scene with a
wide Tukey scale (coarse to fine): the pose moves most in the first steps, where a few hundred
points fix it as well as thousands, and the wide scale widens the basin (from 10 deg / 10 mm
starts on partial views, 60 % ended within 3 deg / 3 mm against Open3D's 40 %).

Model frame and camera frame in mm; T_scene_model maps model points into the scene (camera).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class IcpSettings:
    """``tukey_k_mm``: Tukey's scale (mm); ``max_corr_mm``: the farthest correspondence (mm);
    ``iterations``: at most this many steps in all; ``coarse_points``: the scene subset of the
    coarse stage (0: no coarse stage); ``coarse_iterations``: its steps at most; ``fine_points``:
    the fine stage's subset (0: every point); ``tol_deg`` / ``tol_mm``: a step smaller than both
    ends a stage (well below a D435's 1 deg / 1 mm floor: steps of that size are the chatter of
    correspondences moving between samples)."""

    tukey_k_mm: float
    max_corr_mm: float
    iterations: int = 40
    coarse_points: int = 300
    coarse_iterations: int = 15
    fine_points: int = 1500
    tol_deg: float = 0.05
    tol_mm: float = 0.02


class _Level:
    """One grid: the index of the sample nearest each cell's centre (-1: none within ``pad_mm``)."""

    def __init__(self, points: np.ndarray, tree, cell_mm: float, pad_mm: float):
        self.cell_mm = float(cell_mm)
        self.reach_mm = pad_mm - 0.5 * np.sqrt(3.0) * cell_mm    # a point this close to a sample finds one
        lo, hi = points.min(axis=0) - pad_mm, points.max(axis=0) + pad_mm
        self.origin = lo
        self.shape = np.ceil((hi - lo) / cell_mm).astype(np.int64) + 1
        self.strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1])
        axes = [lo[i] + (np.arange(self.shape[i]) + 0.5) * cell_mm for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        d, idx = tree.query(centres, distance_upper_bound=pad_mm)
        self.index = np.where(np.isfinite(d), idx, -1).astype(np.int32)

    def lookup(self, p: np.ndarray) -> np.ndarray:
        ijk = np.floor((p - self.origin) / self.cell_mm).astype(np.int64)
        inside = ((ijk >= 0) & (ijk < self.shape)).all(axis=1)
        idx = np.full(len(p), -1, np.int64)
        idx[inside] = self.index[ijk[inside] @ self.strides]
        return idx


class NearestSampleGrid:
    """The nearest model sample (``points``, unit outward ``normals``: (M,3); ``tree``: a cKDTree
    on the points) of every cell of a regular grid over the model's bounding box, so that a
    correspondence is an index computation and a gather instead of a KD-tree search (a
    distance-transform lookup, as in Fitzgibbon 2003). Two grids: 1.5 mm cells within 10 mm of the
    model (ICP, hypothesis scores) and 6 mm cells within 40 mm (the coarse ICP of the rival search,
    32 mm reach); a longer reach falls back to the KD-tree. The sample nearest a cell's centre is at
    most half a cell diagonal (1.3 mm at 1.5 mm) farther than the one nearest the point: the
    point-to-plane residual uses the sample's tangent plane, which that choice hardly changes on a
    smooth bone. Model frame, mm."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, tree):
        self.points, self.normals, self.tree = np.asarray(points, float), np.asarray(normals, float), tree
        self.levels = [_Level(self.points, tree, 1.5, 10.0), _Level(self.points, tree, 6.0, 40.0)]

    def query(self, p: np.ndarray, max_corr_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """(index (N,) of the corresponding sample, ok (N,) where it lies within ``max_corr_mm``)
        for points ``p`` (N,3), model frame, mm."""
        level = next((lv for lv in self.levels if max_corr_mm <= lv.reach_mm), None)
        if level is None:
            d, idx = self.tree.query(p, distance_upper_bound=max_corr_mm)
            return np.where(np.isfinite(d), idx, -1), np.isfinite(d)
        idx = level.lookup(p)
        ok = idx >= 0
        diff = p[ok] - self.points[idx[ok]]
        ok[ok] = np.einsum("ij,ij->i", diff, diff) <= max_corr_mm ** 2
        return idx, ok

    def plane_distance_mm(self, p: np.ndarray, reach_mm: float) -> np.ndarray:
        """(N,) distance (mm) of each point ``p`` (N,3) to the tangent plane of its nearest sample,
        inf where no sample lies within ``reach_mm``: the distance to a smooth surface, to within
        the plane's curvature, and not inflated by the samples' spacing (make ``reach_mm`` the
        distance of interest plus that spacing)."""
        idx, ok = self.query(p, reach_mm)
        d = np.full(len(p), np.inf)
        d[ok] = np.abs(np.einsum("ij,ij->i", p[ok] - self.points[idx[ok]], self.normals[idx[ok]]))
        return d


def exp_twist(x: np.ndarray) -> np.ndarray:
    """4x4 rigid transform of the twist x = (omega (rad), v (mm)), rotation by Rodrigues."""
    w, v = x[:3], x[3:]
    th = float(np.linalg.norm(w))
    T = np.eye(4)
    if th < 1e-12:
        T[:3, 3] = v
        return T
    k = w / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    T[:3, :3] = np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)
    T[:3, 3] = v            # the linearisation's translation; the next step corrects the rest
    return T


def _stage(T: np.ndarray, src: np.ndarray, grid: NearestSampleGrid, s: IcpSettings, iterations: int) -> tuple[np.ndarray, int]:
    """Gauss-Newton steps of T_model_scene on the points ``src`` (scene frame); (T, steps taken)."""
    tol_rad = np.radians(s.tol_deg)
    for it in range(iterations):
        p = src @ T[:3, :3].T + T[:3, 3]
        idx, ok = grid.query(p, s.max_corr_mm)
        if ok.sum() < 6:
            return T, it
        p, q, n = p[ok], grid.points[idx[ok]], grid.normals[idx[ok]]
        r = np.einsum("ij,ij->i", p - q, n)
        u = r / s.tukey_k_mm
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        if not (w > 0).any():
            return T, it
        # linearised about the weighted centroid: rotation and translation decouple (a CT mesh's
        # origin lies far from the knee, where a rotation about it is mostly a translation)
        c = (w[:, None] * p).sum(axis=0) / w.sum()
        J = np.concatenate([np.cross(p - c, n), n], axis=1)
        Jw = J * w[:, None]
        A = Jw.T @ J
        b = -Jw.T @ r
        try:
            x = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            return T, it
        step = exp_twist(x)
        step[:3, 3] += c - step[:3, :3] @ c         # the rotation about c
        T = step @ T
        if np.linalg.norm(x[:3]) < tol_rad and np.linalg.norm(x[3:]) < s.tol_mm:
            return T, it + 1
    return T, iterations


def point_to_plane_icp(scene_pts: np.ndarray, model_grid: NearestSampleGrid, T0_scene_model: np.ndarray, settings: IcpSettings,
                       rng: np.random.Generator | None = None) -> np.ndarray:
    """T_scene_model after robust point-to-plane ICP from ``T0_scene_model`` (4x4). ``scene_pts``:
    (N,3) camera frame, mm (voxelized); ``model_grid``: the model's samples and their lookup
    (model frame, mm). The scene is moved onto the
    model (the model's normals are exact) and the result inverted."""
    src = np.asarray(scene_pts, float)
    T = np.linalg.inv(np.asarray(T0_scene_model, float))
    left = settings.iterations
    if settings.coarse_points and len(src) > 2 * settings.coarse_points:
        rng = rng if rng is not None else np.random.default_rng(0)
        sub = src[rng.choice(len(src), settings.coarse_points, replace=False)]
        # the coarse stage only brings the pose into the fine stage's basin: a wide Tukey scale
        # (the correspondence reach) and a step tolerance 10x the fine one
        coarse = replace(settings, tukey_k_mm=max(settings.tukey_k_mm, settings.max_corr_mm),
                         tol_deg=10 * settings.tol_deg, tol_mm=10 * settings.tol_mm)
        T, used = _stage(T, sub, model_grid, coarse,
                         min(settings.coarse_iterations, left))
        left -= used
    if settings.fine_points and len(src) > settings.fine_points:
        rng = rng if rng is not None else np.random.default_rng(0)
        src = src[rng.choice(len(src), settings.fine_points, replace=False)]
    T, _ = _stage(T, src, model_grid, settings, max(left, 1))
    return np.linalg.inv(T)
