"""Registration of a bone point cloud to its pre-operative model (stable entry point: ``register``).

Global: the 2 point+normal-sets method (hashed oriented-pair invariants of the model, scene bases
drawn in the same length band, a closed-form pose per match, hypotheses scored on a fixed random
subset of scene points). Refinement: robust point-to-plane ICP (Open3D, Tukey loss with its scale
tied to the sensor noise); with the frame's depth image, a second robust ICP that adds the depth
points lying on the posed model's visible surface (the bone seen beyond the mask). Success is
decided by :mod:`.confidence` (free-space evidence from the depth image, support with a floor that
tolerates leaks) and :mod:`.rivals` (no distinct pose may fit the depth image about as well). The
thesis criterion (at least ``min_inlier_ratio`` of the scene points within ``inlier_threshold_mm``
of the posed model) is kept as ``thesis_success``. Scene points are in the camera frame (camera at
the origin, looking down +z), mm.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import pairs as P


@dataclass(frozen=True)
class RegistrationParams:
    voxel_mm: float = 3.0               # scene voxel size
    model_spacing_mm: float = 3.5       # model sample spacing
    band_mm: tuple[float, float] = (20.0, 60.0)
    bases: int = 100                    # scene bases drawn
    max_hits_per_base: int = 30
    score_points: int = 300
    inlier_threshold_mm: float = 2.0
    min_inlier_ratio: float = 0.8
    sensor_sigma_mm: float = 1.0        # Tukey scale = 2 sigma
    icp_iterations: int = 40
    refine_top: int = 3
    min_points: int = 100
    seed: int = 0


@dataclass
class Registration:
    """``success``: the pose passed the confidence test (:mod:`.confidence`); ``thesis_success``:
    the thesis criterion (inlier_ratio >= min_inlier_ratio); ``evidence``: the test's numbers."""

    T_scene_model: np.ndarray
    inlier_ratio: float
    rmse_mm: float
    success: bool
    seconds: float
    converged: bool = True
    mode: str = "global"
    points_used: int = 0
    reason: str = ""
    thesis_success: bool = False
    evidence: object = None


@dataclass
class _Model:
    points: np.ndarray
    normals: np.ndarray
    table: P.PairTable
    dense_tree: object
    mesh: object
    raycaster: object = None
    bbox: np.ndarray | None = None


def _as_mesh(model_mesh):
    import trimesh

    if isinstance(model_mesh, trimesh.Trimesh):
        return model_mesh
    path = Path(model_mesh)
    if not path.is_file():
        raise InputError(f"model mesh {path} does not exist")
    return trimesh.load(path, force="mesh")


def _sample_model(mesh, spacing_mm: float, seed: int):
    """Points about ``spacing_mm`` apart over the surface (dense random samples thinned on a
    voxel grid), with outward face normals."""
    import trimesh

    n = int(np.clip(4 * mesh.area / (spacing_mm ** 2), 2000, 400_000))
    pts, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    cell = np.floor(np.asarray(pts) / spacing_mm).astype(np.int64)
    _, first = np.unique(cell, axis=0, return_index=True)
    first = np.sort(first)
    return np.asarray(pts, float)[first], np.asarray(mesh.face_normals[faces[first]], float)


_MODEL_CACHE: dict[tuple, _Model] = {}


def prepare_model(model_mesh, params: RegistrationParams = RegistrationParams()) -> _Model:
    """The model side (samples, hashed pair table, dense KD-tree), built once per mesh and
    parameters and cached in the process (keyed by a digest of vertices and faces)."""
    import hashlib

    from scipy.spatial import cKDTree

    mesh = _as_mesh(model_mesh)
    digest = hashlib.sha1(np.ascontiguousarray(mesh.vertices, np.float64).tobytes()
                          + np.ascontiguousarray(mesh.faces, np.int64).tobytes()).hexdigest()
    key = (digest, params.model_spacing_mm, tuple(params.band_mm), params.seed)
    if key not in _MODEL_CACHE:
        pts, nrm = _sample_model(mesh, params.model_spacing_mm, params.seed)
        table = P.build_pair_table(pts, nrm, tuple(params.band_mm))
        dense, _ = _sample_model(mesh, 1.0, params.seed + 1)
        if len(_MODEL_CACHE) >= 16:         # e.g. the 8 objects of a BOP scene, or many sessions' bones
            _MODEL_CACHE.pop(next(iter(_MODEL_CACHE)))
        from .confidence import mesh_raycaster

        corners = np.array([[x, y, z] for x in mesh.bounds[:, 0] for y in mesh.bounds[:, 1] for z in mesh.bounds[:, 2]])
        _MODEL_CACHE[key] = _Model(pts, nrm, table, cKDTree(dense), mesh,
                                   mesh_raycaster(mesh.vertices, mesh.faces), corners)
    return _MODEL_CACHE[key]


def _prepare_scene(points, normals, voxel_mm: float):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    pc = pc.voxel_down_sample(voxel_mm)
    if normals is None or not pc.has_normals():
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel_mm, max_nn=30))
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return np.asarray(pc.points), np.asarray(pc.normals)


def _inlier_stats(T, scene_pts, tree, thr):
    inv = np.linalg.inv(T)
    d, _ = tree.query(scene_pts @ inv[:3, :3].T + inv[:3, 3])
    inl = d <= thr
    return float(inl.mean()), float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")


def _scores(T: np.ndarray, pts: np.ndarray, tree, thr: float, chunk: int = 2048) -> np.ndarray:
    """Fraction of ``pts`` (scene) within ``thr`` of the model for each (N,4,4) T_scene_model."""
    inv_R = np.transpose(T[:, :3, :3], (0, 2, 1))
    inv_t = -np.einsum("nij,nj->ni", inv_R, T[:, :3, 3])
    out = np.empty(len(T))
    for s in range(0, len(T), chunk):
        local = np.einsum("nij,mj->nmi", inv_R[s:s + chunk], pts) + inv_t[s:s + chunk, None, :]
        d, _ = tree.query(local.reshape(-1, 3), distance_upper_bound=thr)
        out[s:s + chunk] = np.isfinite(d).reshape(len(local), -1).mean(axis=1)
    return out


def _global(scene_pts, scene_nrm, model: _Model, prm: RegistrationParams, rng):
    from scipy.spatial import cKDTree

    tree = cKDTree(scene_pts)
    n = len(scene_pts)
    first = rng.integers(0, n, prm.bases * 3)
    nb = tree.query_ball_point(scene_pts[first], prm.band_mm[1])
    b1, b2 = [], []
    for i, cand in zip(first, nb):
        cand = np.asarray(cand)
        if len(cand) == 0:
            continue
        cand = cand[np.linalg.norm(scene_pts[cand] - scene_pts[i], axis=1) >= prm.band_mm[0]]
        if len(cand):
            b1.append(i)
            b2.append(int(rng.choice(cand)))
        if len(b1) >= prm.bases:
            break
    if not b1:
        return None
    b1, b2 = np.array(b1), np.array(b2)
    L, t1, t2, phi, ok = P.invariants(scene_pts[b1], scene_nrm[b1], scene_pts[b2], scene_nrm[b2])
    b1, b2 = b1[ok], b2[ok]
    k, mi, mj = P.lookup(model.table, L[ok], t1[ok], t2[ok], phi[ok], prm.max_hits_per_base, rng)
    if len(k) == 0:
        return None
    T = P.poses_from_matches(scene_pts[b1[k]], scene_nrm[b1[k]], scene_pts[b2[k]], scene_nrm[b2[k]],
                             model.points[mi], model.normals[mi], model.points[mj], model.normals[mj])
    sub = scene_pts[rng.choice(n, min(n, prm.score_points), replace=False)]
    # score = fraction of a fixed random scene subset within 2 x threshold of the model: first on
    # 30 points for every hypothesis, then on the whole subset for the best 300
    coarse = _scores(T, sub[:30], model.dense_tree, 2 * prm.inlier_threshold_mm)
    keep = np.argsort(-coarse)[:300]
    T = T[keep]
    scores = _scores(T, sub, model.dense_tree, 2 * prm.inlier_threshold_mm)
    order = np.argsort(-scores)
    picked = []
    for idx in order:
        if len(picked) >= prm.refine_top:
            break
        if all(np.linalg.norm(T[idx][:3, 3] - T[j][:3, 3]) > 5 for j in picked):
            picked.append(idx)
    return [T[i] for i in picked]


def _icp(scene_pts, model: _Model, T0, prm: RegistrationParams):
    """Robust point-to-plane ICP of the model samples onto the scene (Tukey, k = 2 sigma)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene_pts))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.points))
    tgt.normals = o3d.utility.Vector3dVector(model.normals)
    loss = reg.TukeyLoss(k=2.0 * prm.sensor_sigma_mm)
    # register scene -> model (model has exact normals), then invert
    res = reg.registration_icp(src, tgt, 4.0 * prm.inlier_threshold_mm, np.linalg.inv(T0),
                               reg.TransformationEstimationPointToPlane(loss),
                               reg.ICPConvergenceCriteria(max_iteration=prm.icp_iterations))
    return np.linalg.inv(np.asarray(res.transformation))


def refine_with_depth(T: np.ndarray, scene_points: np.ndarray, model: _Model, depth_mm: np.ndarray, intr,
                      prm: RegistrationParams, iterations: int = 2) -> np.ndarray:
    """Robust ICP again, on the segmented points plus the depth-image points that lie on the posed
    model's visible surface (:func:`.confidence.depth_support_points`): a small or leaky mask no
    longer limits how much of the exposed bone constrains the pose."""
    from .confidence import depth_support_points

    for _ in range(iterations):
        extra = depth_support_points(T, model.raycaster, model.bbox, depth_mm, intr)
        if len(extra) < 50:
            break
        both, _ = _prepare_scene(np.concatenate([scene_points, extra]), None, prm.voxel_mm)
        T = _icp(both, model, T, prm)
    return T


def _settle_rivals(best: Registration, pts, scene_pts, model: _Model, prm: RegistrationParams, conf, depth_mm, intr,
                   prior=None, max_rounds: int = 3) -> Registration:
    """The accepted pose against its strongest distinct rival (:mod:`.rivals`): a rival the depth
    image confirms more replaces it (then faces its own rivals); one that comes within
    ``conf.max_rival_ratio`` of it makes the frame ambiguous, and the pose is refused. ``prior``:
    the previous frame's pose, for a tracked pose."""
    from .rivals import strongest_rival

    for _ in range(max_rounds):
        rival = strongest_rival(best.T_scene_model, best.evidence, pts, scene_pts, model, prm, conf,
                                depth_mm=depth_mm, intr=intr, prior=prior)
        if rival is None:
            best.evidence.rival_ratio = 0.0
            return best
        best.evidence.rival_ratio = rival.ratio
        best.evidence.rival = (f"{rival.start}: {rival.rotation_deg:.1f} deg, {rival.translation_mm:.1f} mm away, "
                               f"{rival.ratio:.0%} of the confirmed pixels")
        if rival.ratio <= 1.0:
            break
        ratio, rmse = _inlier_stats(rival.T_scene_model, pts, model.dense_tree, prm.inlier_threshold_mm)
        best = Registration(rival.T_scene_model, ratio, rmse, True, 0.0, True, best.mode, len(pts),
                            thesis_success=ratio >= prm.min_inlier_ratio, evidence=rival.evidence)
    if best.evidence.rival_ratio >= conf.max_rival_ratio:
        best.success = False
        best.evidence.accepted = False
        best.evidence.reason = f"ambiguous: a distinct pose ({best.evidence.rival}) fits the depth image about as well"
    return best


def register(scene_points_mm, model_mesh, *, scene_normals=None, init=None,
             params: RegistrationParams | None = None, depth_mm: np.ndarray | None = None,
             intrinsics=None, confidence=None) -> Registration:
    """Register a bone cloud (camera frame, mm) to its pre-operative model mesh (mm).

    ``init``: a 4x4 T_scene_model to refine first (tracking); the global search runs when there
    is none or its refinement fails the success test. ``depth_mm`` + ``intrinsics``: the frame's
    depth image aligned to the camera of the scene points, the evidence of the success test
    (without it the test rasterizes the scene points, which sees only the segmented footprint);
    ``confidence``: :class:`.confidence.ConfidenceParams`.
    """
    from .confidence import ConfidenceParams, pose_evidence

    prm = params or RegistrationParams()
    conf = confidence or ConfidenceParams(inlier_threshold_mm=prm.inlier_threshold_mm)
    t0 = time.perf_counter()
    pts = np.asarray(scene_points_mm, float).reshape(-1, 3)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        # NaN/inf points (invalid depth) are dropped, and their count is recorded as the reason
        pts, scene_normals = pts[finite], (None if scene_normals is None else np.asarray(scene_normals)[finite])

    def failed(reason: str) -> Registration:
        return Registration(np.eye(4), 0.0, float("inf"), False, time.perf_counter() - t0, False, "global",
                            len(pts), reason)

    if len(pts) < prm.min_points:
        return failed(f"{len(pts)} points, fewer than {prm.min_points}")
    # a planar (or linear) patch constrains no full pose: ICP would slide it onto any flat region
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False) / np.sqrt(len(pts))
    if sv[0] < 2.0:     # a bone surface seen at 0.1-1 m spans centimetres: this is another unit
        return failed(f"cloud spread {sv[0]:.3g} mm is no bone surface: wrong units (metres?); "
                      f"register takes millimetres")
    if sv[2] < 0.05 * sv[0] or sv[2] < 1.0:
        return failed(f"degenerate cloud: spread {sv.round(1).tolist()} mm along its axes (planar or linear)")
    mesh = _as_mesh(model_mesh)
    if float(np.linalg.norm(mesh.extents)) < 2.0:
        raise InputError(f"model mesh is {np.linalg.norm(mesh.extents):.3g} units across: metres? "
                         f"register takes millimetres (lib.mesh.load_mesh_mm converts)")
    model = prepare_model(mesh, prm)
    scene_pts, scene_nrm = _prepare_scene(pts, scene_normals, prm.voxel_mm)
    rng = np.random.default_rng(prm.seed)
    best = None
    candidates = [("tracked", np.asarray(init, float))] if init is not None else []
    for attempt in ("tracked", "global"):
        if attempt == "global":
            hyps = _global(scene_pts, scene_nrm, model, prm, rng) if best is None or not best.success else []
            candidates = [("global", T) for T in (hyps or [])]
        for mode, T in candidates:
            T = _icp(scene_pts, model, T, prm)
            poses = [T]
            if depth_mm is not None and intrinsics is not None:
                # the depth points pull the pose out of a patch's local minimum; the segmented
                # points alone then fit it again (the depth band also holds cartilage and tissue a
                # few mm from the bone). All three are judged, the depth image deciding.
                T_depth = refine_with_depth(T, pts, model, depth_mm, intrinsics, prm)
                poses += [T_depth, _icp(scene_pts, model, T_depth, prm)]
            for T in poses:
                ratio, rmse = _inlier_stats(T, pts, model.dense_tree, prm.inlier_threshold_mm)
                ev = pose_evidence(T, pts, model.raycaster, model.bbox, model.dense_tree, depth_mm=depth_mm,
                                   intr=intrinsics, params=conf)
                r = Registration(T, ratio, rmse, ev.accepted, 0.0, True, mode, len(pts),
                                 thesis_success=ratio >= prm.min_inlier_ratio, evidence=ev)
                # an accepted pose beats any refused one; among equals, the one the depth image
                # confirms most, then the better supported
                rank = (r.success, round(ev.consistent_ratio, 2), r.inlier_ratio)
                if best is None or rank > (best.success, round(best.evidence.consistent_ratio, 2), best.inlier_ratio):
                    best = r
        candidates = []
        if best is not None and best.success:
            break
    if best is None:
        return failed("no pose hypothesis (no matching pair invariants)")
    if best.success and np.isfinite(conf.max_rival_ratio):
        best = _settle_rivals(best, pts, scene_pts, model, prm, conf, depth_mm, intrinsics,
                              prior=np.asarray(init, float) if best.mode == "tracked" else None)
    best.seconds = time.perf_counter() - t0
    if not best.success:
        best.reason = best.evidence.reason
    if not finite.all():
        best.reason = (best.reason + "; " if best.reason else "") + f"{int((~finite).sum())} non-finite points dropped"
    return best
