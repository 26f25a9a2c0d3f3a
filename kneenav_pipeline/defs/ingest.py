"""Ingest stage: recording -> 10 fps frames + matched depth -> marker poses -> inpainted frames."""

from ._placeholder import placeholder_asset

GROUP = "ingest"
ISSUE = 4

recording = placeholder_asset(
    "recording", group=GROUP, deps=[], issue=ISSUE,
    what="Metadata of the session's RealSense recording (streams, intrinsics, extrinsics, frame counts).")
frames = placeholder_asset(
    "frames", group=GROUP, deps=["recording"], issue=ISSUE,
    what="Color frames at 10 fps (FFmpeg fps filter) with the nearest depth frame as 16-bit PNG.")
marker_poses = placeholder_asset(
    "marker_poses", group=GROUP, deps=["frames"], issue=ISSUE,
    what="ArUco marker detections and T_cam_marker poses (solvePnP IPPE square) per frame.")
inpainted_frames = placeholder_asset(
    "inpainted_frames", group=GROUP, deps=["frames", "marker_poses"], issue=ISSUE,
    what="Frames with the markers and their pins masked and inpainted.")

assets = [recording, frames, marker_poses, inpainted_frames]
asset_checks = []
