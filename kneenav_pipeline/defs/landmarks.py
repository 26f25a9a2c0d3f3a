"""Landmark stage: labels, per-landmark U-Nets, predictions and the geometric alternative."""

from ._placeholder import placeholder_asset

GROUP = "landmarks"
ISSUE = 7

landmark_labels = placeholder_asset(
    "landmark_labels", group=GROUP, deps=["bone_registrations", "marker_poses", "propagated_labels"],
    issue=ISSUE, what="Model-frame landmarks projected into every frame where they lie on visible bone.")
landmark_model = placeholder_asset(
    "landmark_model", group=GROUP, deps=["landmark_labels"], issue=ISSUE, partitioned=False,
    what="One binary U-Net per landmark, trained on the training sessions.")
landmark_predictions = placeholder_asset(
    "landmark_predictions", group=GROUP, deps=["landmark_model", "inpainted_frames", "bone_registrations"],
    issue=ISSUE, what="Landmark predictions (deep-learning and geometric) with their errors.")

assets = [landmark_labels, landmark_model, landmark_predictions]
asset_checks = []
