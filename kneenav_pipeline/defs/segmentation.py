"""Segmentation stage: propagated labels, CV search, the final model, bone masks."""

from ._placeholder import placeholder_asset

GROUP = "segmentation"
ISSUE = 5

propagated_labels = placeholder_asset(
    "propagated_labels", group=GROUP, deps=["inpainted_frames"], issue=ISSUE,
    what="Bone labels for every frame, propagated semi-supervised from the manual labels.")
segmentation_search = placeholder_asset(
    "segmentation_search", group=GROUP, deps=["propagated_labels"], issue=ISSUE, partitioned=False,
    what="Leave-one-subject-out cross-validated random search over the TernausNet hyper-parameters.")
segmentation_model = placeholder_asset(
    "segmentation_model", group=GROUP, deps=["segmentation_search", "propagated_labels"], issue=ISSUE,
    partitioned=False, what="The final femur/tibia TernausNet model trained on all training sessions.")
bone_masks = placeholder_asset(
    "bone_masks", group=GROUP, deps=["segmentation_model", "inpainted_frames"], issue=ISSUE,
    what="Per-frame 3-class bone masks (0 background, 1 femur, 2 tibia) predicted by the model.")

assets = [propagated_labels, segmentation_search, segmentation_model, bone_masks]
asset_checks = []
