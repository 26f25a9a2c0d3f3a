"""Report stage: the self-contained HTML report per session."""

from ._placeholder import placeholder_asset

GROUP = "report"
ISSUE = 8

session_report = placeholder_asset(
    "session_report", group=GROUP, issue=ISSUE,
    deps=["recording", "frames", "bone_masks", "registration_evaluation", "landmark_predictions"],
    what="A self-contained HTML report per session with its figures.")

assets = [session_report]
asset_checks = []
