"""``register``: the stages composed, in the order the cloud passes them.

check (units, degeneracy) -> model (:mod:`.model`, cached) -> scene (:mod:`.scene`: voxels,
normals) -> tracked start or global search (:mod:`.search`) -> refinement (:mod:`.refine`: ICP,
depth) -> evidence (:mod:`.confidence`) -> rivals (:mod:`.rivals`). Camera frame, mm.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import InputError
from .confidence import ConfidenceParams, pose_evidence
from .model import PreparedModel, as_mesh, prepare_model
from .params import Registration, RegistrationParams
from .refine import icp, refine_with_depth
from .rivals import strongest_rival
from .scene import cloud_problem, prepare_scene
from .search import global_hypotheses


def _settle_rivals(best: Registration, pts, scene_pts, model: PreparedModel, prm: RegistrationParams,
                   conf: ConfidenceParams, depth_mm, intr, prior=None, max_rounds: int = 3) -> Registration:
    """The accepted pose against its strongest distinct rival (:mod:`.rivals`): a rival the depth
    image confirms more replaces it (then faces its own rivals); one that comes within
    ``conf.max_rival_ratio`` of it makes the frame ambiguous, and the pose is refused. ``prior``:
    the previous frame's pose, for a tracked pose."""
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
        ratio, rmse = model.inlier_stats(rival.T_scene_model, pts, prm.inlier_threshold_mm)
        best = Registration(rival.T_scene_model, ratio, rmse, True, 0.0, True, best.mode, len(pts),
                            thesis_success=ratio >= prm.min_inlier_ratio, evidence=rival.evidence)
    if best.evidence.rival_ratio >= conf.max_rival_ratio:
        best.success = False
        best.evidence.accepted = False
        best.evidence.reason = f"ambiguous: a distinct pose ({best.evidence.rival}) fits the depth image about as well"
    return best


def refined_candidates(T0: np.ndarray, pts: np.ndarray, scene_pts: np.ndarray, model: PreparedModel,
                       prm: RegistrationParams, depth_mm=None, intr=None) -> list[np.ndarray]:
    """The poses a start ``T0`` refines to: ICP on the voxelized scene; with a depth image also the
    depth refinement and ICP again from it (the depth points pull the pose out of a patch's local
    minimum; the segmented points alone then fit it again, the depth band also holding cartilage
    and tissue a few mm from the bone). All are judged, the depth image deciding."""
    T = icp(scene_pts, model, T0, prm)
    poses = [T]
    if depth_mm is not None and intr is not None:
        T_depth = refine_with_depth(T, pts, model, depth_mm, intr, prm)
        poses += [T_depth, icp(scene_pts, model, T_depth, prm)]
    return poses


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
    problem = cloud_problem(pts)
    if problem:
        return failed(problem)
    mesh = as_mesh(model_mesh)
    if float(np.linalg.norm(mesh.extents)) < 2.0:
        raise InputError(f"model mesh is {np.linalg.norm(mesh.extents):.3g} units across: metres? "
                         f"register takes millimetres (lib.mesh.load_mesh_mm converts)")
    model = prepare_model(mesh, prm)
    scene_pts, scene_nrm = prepare_scene(pts, scene_normals, prm.voxel_mm)
    rng = np.random.default_rng(prm.seed)
    best = None
    candidates = [("tracked", np.asarray(init, float))] if init is not None else []
    for attempt in ("tracked", "global"):
        if attempt == "global":
            hyps = global_hypotheses(scene_pts, scene_nrm, model, prm, rng) if best is None or not best.success else []
            candidates = [("global", T) for T in hyps]
        for mode, T0 in candidates:
            for T in refined_candidates(T0, pts, scene_pts, model, prm, depth_mm, intrinsics):
                ratio, rmse = model.inlier_stats(T, pts, prm.inlier_threshold_mm)
                same = conf.inlier_threshold_mm == prm.inlier_threshold_mm      # the support is that ratio
                ev = pose_evidence(T, pts, model, depth_mm=depth_mm, intr=intrinsics, params=conf,
                                   support=ratio if same else None)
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
