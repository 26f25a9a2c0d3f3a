"""``register``: the stages composed, in the order the cloud passes them.

check (units, degeneracy) -> model (:mod:`.model`, cached) -> scene (:mod:`.scene`: voxels,
normals) -> with a previous pose, tracking (:mod:`.tracking`: ICP, depth refinement, the test;
done when it passes) -> else the global search (:mod:`.search`) -> coarse to fine
(:func:`coarse_to_fine`: ICP and the evidence of :mod:`.confidence` for every start, then the depth
refinement of :mod:`.refine` for the best) -> rivals (:mod:`.rivals`). Camera frame, mm.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import InputError
from ..depth_reads import WindowMedianDepth
from .confidence import ConfidenceParams, judge_pose, pose_evidence
from .model import PreparedModel, as_mesh, prepare_model
from .params import Registration, RegistrationParams
from .refine import icp, refine_with_depth
from .rivals import strongest_rival
from .scene import cloud_problem, prepare_scene
from .search import global_hypotheses
from .tracking import track_pose


def settle_rivals(best: Registration, pts, scene_pts, model: PreparedModel, prm: RegistrationParams,
                  conf: ConfidenceParams, depth_mm, intr, prior=None, max_rounds: int = 3,
                  support_pts=None) -> Registration:
    """The accepted pose against its strongest distinct rival (:mod:`.rivals`): a rival the depth
    image confirms more replaces it (then faces its own rivals); one that comes within
    ``conf.max_rival_ratio`` of it makes the frame ambiguous, and the pose is refused. ``prior``:
    the previous frame's pose (``register`` runs this on global poses only; ``bench registration``
    runs it on tracked ones to measure what the tracking rule leaves out); ``support_pts``: the
    subset the support is counted on."""
    for _ in range(max_rounds):
        rival = strongest_rival(best.T_scene_model, best.evidence, pts, scene_pts, model, prm, conf,
                                depth_mm=depth_mm, intr=intr, prior=prior, support_pts=support_pts)
        if rival is None:
            best.evidence.rival_ratio = 0.0
            return best
        best.evidence.rival_ratio = rival.ratio
        best.evidence.rival = (f"{rival.start}: {rival.rotation_deg:.1f} deg, {rival.translation_mm:.1f} mm away, "
                               f"{rival.ratio:.0%} of the confirmed pixels")
        if rival.ratio <= 1.0:
            break
        ratio, rmse = model.inlier_stats(rival.T_scene_model, support_pts if support_pts is not None else pts,
                                         prm.inlier_threshold_mm)
        best = Registration(rival.T_scene_model, ratio, rmse, True, 0.0, True, best.mode, len(pts),
                            thesis_success=ratio >= prm.min_inlier_ratio, evidence=rival.evidence)
    if best.evidence.rival_ratio >= conf.max_rival_ratio:
        best.success = False
        best.evidence.accepted = False
        best.evidence.reason = f"ambiguous: a distinct pose ({best.evidence.rival}) fits the depth image about as well"
    return best


def support_subset(pts: np.ndarray, prm: RegistrationParams) -> np.ndarray:
    """The fixed random subset (at most ``prm.support_points``) of the cloud that candidate poses
    are ranked on: its inlier ratio is the cloud's to about 1 % (binomial, 2000 points)."""
    if len(pts) <= prm.support_points:
        return pts
    return pts[np.random.default_rng(prm.seed + 1).choice(len(pts), prm.support_points, replace=False)]


def _exact_support(best: Registration, pts, model: PreparedModel, prm: RegistrationParams, conf: ConfidenceParams,
                   depth_mm, intr) -> Registration:
    """The chosen pose's inlier ratio and RMSE over every point; the test judged again on it when
    that moves the support across the test's minimum."""
    ratio, rmse = model.inlier_stats(best.T_scene_model, pts, prm.inlier_threshold_mm)
    best.inlier_ratio, best.rmse_mm, best.thesis_success = ratio, rmse, ratio >= prm.min_inlier_ratio
    ev = best.evidence
    if conf.inlier_threshold_mm == prm.inlier_threshold_mm and ev is not None \
            and (ratio >= conf.min_support) != (ev.support >= conf.min_support):
        rival_ratio, rival = ev.rival_ratio, ev.rival
        ev = pose_evidence(best.T_scene_model, pts, model, depth_mm=depth_mm, intr=intr, params=conf, support=ratio)
        ev.rival_ratio, ev.rival = rival_ratio, rival
        best.evidence, best.success = ev, ev.accepted
    elif ev is not None and conf.inlier_threshold_mm == prm.inlier_threshold_mm:
        ev.support = ratio
    return best


def _rank(r: Registration) -> tuple:
    """An accepted pose beats any refused one; among equals, the one the depth image confirms most,
    then the better supported."""
    return r.success, round(r.evidence.consistent_ratio, 2), r.inlier_ratio


def coarse_to_fine(hypotheses, pts: np.ndarray, sub: np.ndarray, scene_pts: np.ndarray, model: PreparedModel,
                   prm: RegistrationParams, conf: ConfidenceParams, depth_mm=None, intr=None) -> Registration | None:
    """The best judged pose from the global search's starts (None: no start).

    Coarse: every start is refined by ICP on the voxelized scene and judged. Fine, on the pose
    ranked first only (:func:`_rank`) and with a depth image: the depth refinement, then ICP again
    from it (the depth points pull a pose out of a patch's local minimum; the segmented points
    alone then fit it again, the depth band also holding cartilage and tissue a few mm from the
    bone), each judged. Why the first only: over the 150 frames of ``bench registration``'s speed
    set, no start whose ICP pose the test refused was accepted after the depth refinement, and the
    refinement of accepted ones did not lower their error (README, issue 24), while refining every
    start cost half of the global registration's time."""
    best = None
    for T0 in hypotheses:
        r = judge_pose(icp(scene_pts, model, T0, prm), "global", pts, sub, model, prm, conf, depth_mm=depth_mm, intr=intr)
        if best is None or _rank(r) > _rank(best):
            best = r
    if best is None or depth_mm is None or intr is None:
        return best
    T_depth = refine_with_depth(best.T_scene_model, pts, model, depth_mm, intr, prm)
    for T in (T_depth, icp(scene_pts, model, T_depth, prm)):
        r = judge_pose(T, "global", pts, sub, model, prm, conf, depth_mm=depth_mm, intr=intr)
        if _rank(r) > _rank(best):
            best = r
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
    if depth_mm is not None and not isinstance(depth_mm, WindowMedianDepth):
        depth_mm = WindowMedianDepth(depth_mm)      # every candidate reads the frame's medians once
    # a tracked frame needs no scene normals (ICP uses the model's): estimated only for the search
    scene_pts, scene_nrm = prepare_scene(pts, scene_normals, prm.voxel_mm,
                                         with_normals=init is None or scene_normals is not None)
    rng = np.random.default_rng(prm.seed)
    sub = support_subset(pts, prm)
    best = None
    if init is not None:
        best = track_pose(pts, scene_pts, model, np.asarray(init, float), prm, conf, support_pts=sub,
                          depth_mm=depth_mm, intr=intrinsics)
        if best.success:        # no rival search on a tracked pose (tracking.py states the rule)
            best = _exact_support(best, pts, model, prm, conf, depth_mm, intrinsics)
            best.seconds = time.perf_counter() - t0
            if best.success:
                return _noted(best, finite)
    # here the track is lost or there was none: the global search
    if scene_nrm is None:
        scene_pts, scene_nrm = prepare_scene(pts, None, prm.voxel_mm)
    found = coarse_to_fine(global_hypotheses(scene_pts, scene_nrm, model, prm, rng), pts, sub, scene_pts, model,
                           prm, conf, depth_mm, intrinsics)
    if found is not None and (best is None or _rank(found) > _rank(best)):
        best = found            # a lost track's own pose stays when the search finds nothing better
    if best is None:
        return failed("no pose hypothesis (no matching pair invariants)")
    best = _exact_support(best, pts, model, prm, conf, depth_mm, intrinsics)
    if best.success and np.isfinite(conf.max_rival_ratio):
        best = settle_rivals(best, pts, scene_pts, model, prm, conf, depth_mm, intrinsics, support_pts=sub)
        if len(sub) < len(pts):
            best = _exact_support(best, pts, model, prm, conf, depth_mm, intrinsics)
    best.seconds = time.perf_counter() - t0
    return _noted(best, finite)


def _noted(best: Registration, finite: np.ndarray) -> Registration:
    """The result with its reason: the test's, and the non-finite points dropped."""
    if not best.success:
        best.reason = best.evidence.reason
    if not finite.all():
        best.reason = (best.reason + "; " if best.reason else "") + f"{int((~finite).sum())} non-finite points dropped"
    return best
