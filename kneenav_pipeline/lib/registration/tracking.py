"""Tracking: the pose of a frame from the previous frame's accepted pose.

A hand-held camera at 10 fps moves the bone by a few degrees and millimetres between frames, well
inside ICP's basin, so a tracked frame needs no global search: one robust ICP from the previous
pose, one depth refinement (:func:`.refine.refine_with_depth`: the depth image's points on the
posed model's visible surface), and the cheap validity check: the success test's evidence at the
result (:func:`.confidence.pose_evidence`, one rendering of the model) and the motion since the
previous frame (at most ``max_motion_deg`` / ``max_motion_mm``, a frame's worth). A frame that
fails it has lost the track, and ``register`` runs the global search.

The rival search (:mod:`.rivals`) does not run on a tracked frame. The rule: the previous frame's
pose faced its rivals when the global search acquired it, and the rivals that matter lie 4-16 deg
or 180 deg from the pose, farther than the bone moves in a frame; a tracked pose inherits that
check, and every re-acquisition by the global search faces them again. What the rule costs in
precision is measured by ``kneenav bench registration`` (tracking section) and
``bench confidence-scene`` (the stage's own decisions). Camera frame, mm.
"""

from __future__ import annotations

import numpy as np

from ..camera import invert_T, rotation_error_deg, transform_points, translation_error_mm
from .confidence import ConfidenceParams, judge_pose
from .model import PreparedModel
from .params import Registration, RegistrationParams
from .refine import icp, refine_with_depth


def frame_motion(T: np.ndarray, T_prev: np.ndarray, centre_cam_mm: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation mm) between a pose and the previous frame's, the translation of
    the model point that ``T_prev`` puts at ``centre_cam_mm`` (camera frame; the cloud's centroid)."""
    centre_model = transform_points(invert_T(T_prev), np.asarray(centre_cam_mm, float)[None])[0]
    return rotation_error_deg(T[:3, :3], T_prev[:3, :3]), translation_error_mm(T, T_prev, centre_model)


def track_pose(pts: np.ndarray, scene_pts: np.ndarray, model: PreparedModel, T_prev: np.ndarray,
               prm: RegistrationParams, conf: ConfidenceParams, *, support_pts: np.ndarray,
               depth_mm: np.ndarray | None = None, intr=None) -> Registration:
    """The tracked T_scene_model of a cloud (``pts`` (N,3), its voxelized ``scene_pts``) from the
    previous frame's accepted ``T_prev`` (4x4), with the success test's evidence and the motion
    check; ``support_pts``: the subset the support is counted on (``pipeline.support_subset``).
    ``success`` False (with the reason) when the frame has lost the track."""
    # ICP on the segmented points first: the depth image's points near the model are chosen at the
    # pose they refine, and the previous frame's pose is a frame's motion off (starting the depth
    # refinement there lost the track in 22 of 26 frames of a 10 fps femur sequence; this, none)
    T = icp(scene_pts, model, T_prev, prm, coarse=False)
    if depth_mm is not None and intr is not None:
        T = refine_with_depth(T, pts, model, depth_mm, intr, prm, iterations=1)
    r = judge_pose(T, "tracked", pts, support_pts, model, prm, conf, depth_mm=depth_mm, intr=intr)
    ev = r.evidence
    rot, trans = frame_motion(T, T_prev, pts.mean(axis=0))
    if ev.accepted and (rot > conf.max_motion_deg or trans > conf.max_motion_mm):
        r.success = ev.accepted = False
        ev.reason = (f"moved {rot:.1f} deg / {trans:.1f} mm from the previous frame's pose, more than a frame's "
                     f"motion ({conf.max_motion_deg:g} deg / {conf.max_motion_mm:g} mm)")
    ev.rival_ratio, ev.rival = float("nan"), "not searched: a tracked pose (the acquisition's search holds)"
    return r
