"""Is the pose the only one the data supports? The margin to the strongest distinct rival.

Free space and support judge one pose. On a smooth, largely covered bone (the distal femur under
tissue, 30-40 % of it confirmed by the depth image), a second pose can pass the same test: ICP
minima 4-16 deg away, or the bone turned 180 deg about its long axis or the viewing ray, which
maps a nearly symmetric distal femur onto itself. The depth image confirms both about equally,
so neither can be trusted to 3 deg.

The test here restarts the refinement from the pose turned about three axes through the cloud's
centroid (the viewing ray, the model's long axis, their common normal): by 180 deg, and by
+-``perturb_deg``. Each start goes through the same robust ICP and depth refinement as
``register``; the refinement runs even when ICP alone returns to the pose, because the depth
points can pull it out of a minimum of the segmented points. A 180 deg start goes first through
a coarse ICP (Tukey scale 10 mm, correspondences up to 32 mm): a symmetric counterpart lies
15-25 mm from where the turn about the centroid puts the model, beyond the 2 mm Tukey scale of
the fine ICP.

A rival is a result that passes the free-space test and is farther than ``distinct_deg`` or
``distinct_mm`` from the pose. Its score is the number of model pixels that the depth image
confirms (``PoseEvidence.consistent_ratio x tested_pixels``), and the margin is ``rival_ratio`` =
rival score / the pose's own score. Above 1, the rival explains the frame better and ``register``
adopts it. Close to 1 (``>= ConfidenceParams.max_rival_ratio``), the frame is ambiguous and the
pose is refused. When tracking, the previous frame's pose is evidence too: only rivals within a
frame's motion of it compete.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import turn_about
from .confidence import pose_evidence
from .refine import icp, refine_with_depth
from .tracking import frame_motion


@dataclass
class Rival:
    """The strongest distinct rival of a pose: ``T_scene_model`` (4x4), its ``evidence``, how it
    was started (``start``), how far it lies from the pose (deg, and mm at the cloud centroid), and
    ``ratio`` = its depth-confirmed pixels / the pose's."""

    T_scene_model: np.ndarray
    evidence: object
    start: str
    rotation_deg: float
    translation_mm: float
    ratio: float


def confirmed_pixels(ev) -> float:
    """Model pixels the depth image confirms (within the tolerance): the score rivals compete on."""
    return float(ev.consistent_ratio * ev.tested_pixels)


def _farther(T: np.ndarray, T_ref: np.ndarray, centre: np.ndarray, deg: float, mm: float) -> bool:
    """Whether T differs from T_ref by more than ``deg`` of rotation or ``mm`` at camera-frame ``centre``."""
    rot, trans = frame_motion(T, T_ref, centre)
    return rot > deg or trans > mm


def rival_starts(T_scene_model: np.ndarray, model_points: np.ndarray, centre: np.ndarray,
                 perturb_deg: float = 10.0) -> list[tuple[str, np.ndarray]]:
    """(name, start pose) turned about the viewing ray through ``centre``, the model's long axis
    (principal axis of ``model_points``, model frame) and their normal: 180 deg and +-``perturb_deg``."""
    ray = centre / np.linalg.norm(centre)
    p = model_points - model_points.mean(axis=0)
    long_axis = T_scene_model[:3, :3] @ np.linalg.svd(p, full_matrices=False)[2][0]
    normal = np.cross(ray, long_axis)
    if np.linalg.norm(normal) < 1e-3:       # long axis along the ray: any normal to the ray
        normal = np.cross(ray, [1.0, 0.0, 0.0] if abs(ray[0]) < 0.9 else [0.0, 1.0, 0.0])
    long_axis = np.cross(normal, ray)       # orthogonal frame: the ray, the long axis seen across it
    starts = []
    for name, axis in (("ray", ray), ("long axis", long_axis), ("normal", normal)):
        starts.append((f"180 deg about the {name}", turn_about(T_scene_model, axis, 180.0, centre)))
        for sign in (1, -1):
            starts.append((f"{sign * perturb_deg:+.0f} deg about the {name}",
                           turn_about(T_scene_model, axis, sign * perturb_deg, centre)))
    return starts


def strongest_rival(T_scene_model: np.ndarray, evidence, scene_points_mm: np.ndarray, scene_pts_voxel: np.ndarray,
                    model, prm, conf, *, depth_mm=None, intr=None, prior: np.ndarray | None = None,
                    support_pts: np.ndarray | None = None) -> Rival | None:
    """The distinct pose (farther than ``conf.distinct_deg`` / ``conf.distinct_mm``) that passes
    the free-space test with the most depth-confirmed pixels, from :func:`rival_starts`; None when
    no start ends at one. ``evidence``: the pose's own :class:`.confidence.PoseEvidence`;
    ``scene_points_mm`` the cloud (camera frame, mm), ``scene_pts_voxel`` its voxelized points
    (ICP input), ``model`` the prepared model, ``prm`` / ``conf`` the registration and test
    parameters. ``prior``: the previous frame's accepted pose when tracking; a bone does not turn
    by 180 deg between frames, so the 180 deg starts are skipped and rivals farther from the prior
    than ``conf.max_motion_deg`` / ``conf.max_motion_mm`` do not count. ``support_pts``: the subset
    of the cloud that the support is counted on (``pipeline.support_subset``; default all)."""
    from dataclasses import replace

    coarse = replace(prm, sensor_sigma_mm=5.0, inlier_threshold_mm=8.0)    # Tukey k = 10 mm, 32 mm reach

    pts = np.asarray(scene_points_mm, float)
    centre = pts.mean(axis=0)
    own = max(confirmed_pixels(evidence), 1.0)
    best = None
    for start, T0 in rival_starts(T_scene_model, model.points, centre, conf.rival_perturb_deg):
        if start.startswith("180"):
            if prior is not None:
                continue
            T0 = icp(scene_pts_voxel, model, T0, coarse)
        T = icp(scene_pts_voxel, model, T0, prm)
        if depth_mm is not None and intr is not None:
            # even a start that ICP brings back to the pose can leave it here: the segmented points
            # may hold a minimum that the depth points on the visible surface pull out of
            T = refine_with_depth(T, pts, model, depth_mm, intr, prm)
        if not _farther(T, T_scene_model, centre, conf.distinct_deg, conf.distinct_mm):
            continue                        # back to the pose itself
        if prior is not None and _farther(T, prior, centre, conf.max_motion_deg, conf.max_motion_mm):
            continue                        # farther from the previous frame than a bone moves in one
        sup = model.inlier_stats(T, support_pts if support_pts is not None else pts, conf.inlier_threshold_mm)[0]
        ev = pose_evidence(T, pts, model, depth_mm=depth_mm, intr=intr, params=conf, support=sup)
        if not ev.accepted:
            continue
        ratio = confirmed_pixels(ev) / own
        if best is None or ratio > best.ratio:
            best = Rival(T, ev, start, *frame_motion(T, T_scene_model, centre), ratio)
    return best
