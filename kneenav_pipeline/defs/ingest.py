"""Ingest stage: recording -> 10 fps frames + matched depth -> marker poses -> inpainted frames."""

import warnings

import pandas as pd
from dagster import (AssetCheckResult, AssetCheckSeverity, AssetExecutionContext, MetadataValue, asset,
                     asset_check)

from ._placeholder import placeholder_asset
from .partitions import sessions_partitions
from .resources import DataLayoutResource, FFmpegResource, ParamsResource

GROUP = "ingest"
ISSUE = 4
# Partitioned asset checks (one result per session) are a preview feature of dagster 1.13.
warnings.filterwarnings("ignore", message="Specifying a partitions_def on an AssetCheckSpec")


def _manifest(data_layout: DataLayoutResource, session: str):
    from ..lib.manifest import load_manifest

    layout = data_layout.layout()
    return layout, load_manifest(layout.manifest_path(session))


@asset(partitions_def=sessions_partitions, group_name=GROUP, code_version="1",
       description="Metadata of the session's RealSense recording: one row per stream (resolution, fps, "
                   "encoding, intrinsics with distortion, depth-to-color extrinsics, depth scale, frame "
                   "counts, dropped frames, duration, device).")
def recording(context: AssetExecutionContext, data_layout: DataLayoutResource) -> pd.DataFrame:
    from ..lib.recording import open_recording

    layout, manifest = _manifest(data_layout, context.partition_key)
    with open_recording(manifest.recording_path(layout.root)) as rec:
        if rec.truncated:
            context.log.warning(f"{rec.path} is truncated: ingesting the {rec.frame_counts['color']} color and "
                                f"{rec.frame_counts['depth']} depth frames before the damage")
        table = rec.metadata_table()
        context.add_output_metadata({
            "path": MetadataValue.path(str(rec.path)), "format": rec.format, "truncated": bool(rec.truncated),
            "duration_s": round(float(rec.duration_s), 3), "depth_scale_m": float(rec.depth_scale_m),
            "color": f"{rec.color.width}x{rec.color.height}", "depth": f"{rec.depth.width}x{rec.depth.height}",
            "frames": MetadataValue.json(rec.frame_counts), "device": rec.device.get("Name", ""),
            "streams": MetadataValue.md(table[["stream", "kind", "width", "height", "fps", "encoding", "frames",
                                               "dropped_frames"]].to_markdown(index=False)),
        })
    return table


@asset_check(asset=recording, partitions_def=sessions_partitions, description="The streams the pipeline needs (color and depth, with intrinsics "
                                          "and a plausible depth scale) are in the recording.")
def recording_has_required_streams(recording: pd.DataFrame) -> AssetCheckResult:
    kinds = set(recording["kind"])
    problems = [f"no {k} stream" for k in ("color", "depth") if k not in kinds]
    vid = recording[recording["kind"].isin(["color", "depth"])]
    if (vid["width"] <= 0).any() or vid["fx"].isna().any():
        problems.append("a video stream has no intrinsics")
    if (vid["frames"] <= 0).any():
        problems.append("a video stream has no frames")
    scale = float(recording["depth_scale_m"].iloc[0]) if len(recording) else 0.0
    if not 1e-5 <= scale <= 0.01:
        problems.append(f"depth scale {scale} m is implausible")
    return AssetCheckResult(passed=bool(not problems), severity=AssetCheckSeverity.ERROR,
                            metadata={"problems": "; ".join(problems) or "none", "streams": ", ".join(sorted(kinds))})


@asset(partitions_def=sessions_partitions, group_name=GROUP, code_version="1", deps=[recording],
       description="Color frames at 10 fps (FFmpeg fps filter, configurable) written as images under "
                   "out/frames/<session>/color, with the depth frame nearest in time (within half a depth "
                   "period, else marked missing) as 16-bit PNG under .../depth. Table: frame index, "
                   "timestamps, paths, color-depth offset.")
def frames(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
           ffmpeg: FFmpegResource) -> pd.DataFrame:
    from ..lib.frames import extract_frames
    from ..lib.recording import open_recording

    layout, manifest = _manifest(data_layout, context.partition_key)
    p = params.stage("ingest").frames
    out_dir = layout.asset_dir("frames", context.partition_key)
    with open_recording(manifest.recording_path(layout.root)) as rec:
        total = rec.frame_counts.get("color", 0)
        done = {"n": 0}

        def progress(n):
            done["n"] += n
            if done["n"] % 300 == 0:
                context.log.info(f"frames: {done['n']}/{total} color frames piped to FFmpeg")

        table = extract_frames(rec, out_dir, fps=p.fps, image_format=p.image_format, jpeg_quality=p.jpeg_quality,
                               ffmpeg_exe=ffmpeg.exe(), progress=progress)
        duration = rec.duration_s
    table.insert(0, "session", context.partition_key)
    context.add_output_metadata({
        "frames": len(table), "fps": float(p.fps), "duration_s": round(float(duration), 3),
        "depth_missing": int(table["depth_missing"].sum()),
        "median_color_depth_offset_ms": float(table["color_depth_offset_ms"].median()) if len(table) else None,
        "dir": MetadataValue.path(str(out_dir)),
    })
    return table


@asset_check(asset=frames, partitions_def=sessions_partitions, description="The frame count matches the recording duration x fps within one frame.")
def frames_count_matches_duration(context, frames: pd.DataFrame, params: ParamsResource) -> AssetCheckResult:
    fps = params.stage("ingest").frames.fps
    if len(frames) == 0:
        return AssetCheckResult(passed=False, metadata={"frames": 0})
    span_s = (frames["color_t_ns"].iloc[-1] - frames["color_t_ns"].iloc[0]) / 1e9
    # the recording lasts span + one source period; the filter emits about duration x fps frames
    expected = (span_s + 1.0 / 30.0) * fps
    return AssetCheckResult(passed=bool(abs(len(frames) - expected) <= 1.0),
                            metadata={"frames": len(frames), "expected": round(float(expected), 2)})


marker_poses = placeholder_asset(
    "marker_poses", group=GROUP, deps=["frames"], issue=ISSUE,
    what="ArUco marker detections and T_cam_marker poses (solvePnP IPPE square) per frame.")
inpainted_frames = placeholder_asset(
    "inpainted_frames", group=GROUP, deps=["frames", "marker_poses"], issue=ISSUE,
    what="Frames with the markers and their pins masked and inpainted.")

assets = [recording, frames, marker_poses, inpainted_frames]
asset_checks = [recording_has_required_streams, frames_count_matches_duration]
