"""Registration stage: bone point clouds, registrations to the pre-op models, their evaluation."""

from ._placeholder import placeholder_asset

GROUP = "registration"
ISSUE = 6

bone_point_clouds = placeholder_asset(
    "bone_point_clouds", group=GROUP, deps=["bone_masks", "frames"], issue=ISSUE,
    what="Per-frame femur and tibia point clouds (mm, color camera frame) from aligned depth.")
bone_registrations = placeholder_asset(
    "bone_registrations", group=GROUP, deps=["bone_point_clouds"], issue=ISSUE,
    what="T_cam_model per frame and bone: 2 point+normal-sets global search + robust ICP.")
registration_evaluation = placeholder_asset(
    "registration_evaluation", group=GROUP, deps=["bone_registrations", "marker_poses"], issue=ISSUE,
    what="Registration accuracy per the thesis protocol (marker-relative) and against ground truth.")

assets = [bone_point_clouds, bone_registrations, registration_evaluation]
asset_checks = []
