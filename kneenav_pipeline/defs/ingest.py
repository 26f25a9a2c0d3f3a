"""Ingest stage: recording -> 10 fps frames + matched depth -> marker poses -> inpainted frames."""

import warnings

import pandas as pd
from dagster import (AssetCheckResult, AssetCheckSeverity, AssetExecutionContext, AssetIn, MetadataValue, asset,
                     asset_check)

from .deployment import asset_kwargs
from .partitions import sessions_partitions
from .progress import progress_logger
from .resources import DataLayoutResource, FFmpegResource, ParamsResource

GROUP = "ingest"
# Partitioned asset checks (one result per session) are a preview feature of dagster 1.13.
warnings.filterwarnings("ignore", message="Specifying a partitions_def on an AssetCheckSpec")


def _manifest(data_layout: DataLayoutResource, session: str):
    from ..lib.manifest import load_manifest

    layout = data_layout.layout()
    return layout, load_manifest(layout.manifest_path(session))


@asset(**asset_kwargs("recording"), partitions_def=sessions_partitions, group_name=GROUP, code_version="3",
       description="Metadata of the session's RealSense recording: one row per stream (resolution, fps, "
                   "encoding, intrinsics with distortion, depth-to-color extrinsics, depth scale, frame "
                   "counts, dropped frames, duration, device).")
def recording(context: AssetExecutionContext, data_layout: DataLayoutResource) -> pd.DataFrame:
    from ..lib.discovery import recording_signature
    from ..lib.recording import RecordingWarning, open_recording

    layout, manifest = _manifest(data_layout, context.partition_key)
    path = manifest.recording_path(layout.root)
    signature = recording_signature(path)      # taken before reading: a file replaced meanwhile re-fires
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RecordingWarning)
        rec = open_recording(path)
    for w in caught:                           # truncation, assumed depth units: to the run's log
        context.log.warning(str(w.message))
    with rec:
        table = rec.metadata_table()
        table["source_size_bytes"], table["source_mtime_ns"] = signature
        context.add_output_metadata({
            "path": MetadataValue.path(str(rec.path)), "format": rec.format, "truncated": bool(rec.truncated),
            "duration_s": round(float(rec.duration_s), 3), "depth_scale_m": float(rec.depth_scale_m),
            "depth_scale_source": rec.depth_scale_source,
            "color": f"{rec.color.width}x{rec.color.height}", "depth": f"{rec.depth.width}x{rec.depth.height}",
            "frames": MetadataValue.json(rec.frame_counts), "device": rec.device.get("Name", ""),
            "streams": MetadataValue.md(table[["stream", "kind", "width", "height", "fps", "encoding", "frames",
                                               "dropped_frames"]].to_markdown(index=False)),
        })
    return table


def _problems_result(problems: list[str], severity: AssetCheckSeverity, **metadata) -> AssetCheckResult:
    """A check result that passes without problems and otherwise names them (the CLI prints it)."""
    text = "; ".join(problems)
    return AssetCheckResult(passed=not problems, severity=severity, description=text or None,
                            metadata={"problems": text or "none", **metadata})


@asset_check(asset=recording, partitions_def=sessions_partitions,
             description="The streams the pipeline needs (color and depth, with intrinsics and a plausible "
                         "depth scale) are in the recording, and its duration and frame counts are plausible.")
def recording_has_required_streams(recording: pd.DataFrame) -> AssetCheckResult:
    from ..lib.recording_checks import required_stream_problems

    return _problems_result(required_stream_problems(recording), AssetCheckSeverity.ERROR,
                            streams=", ".join(sorted(set(recording["kind"]))))


@asset_check(asset=recording, partitions_def=sessions_partitions,
             description="The recording is whole: its depth units are declared, no more than 5 % of a video "
                         "stream's frames were dropped, and it was not cut off.")
def recording_is_complete(recording: pd.DataFrame) -> AssetCheckResult:
    from ..lib.recording_checks import completeness_problems

    return _problems_result(completeness_problems(recording), AssetCheckSeverity.WARN)


@asset(**asset_kwargs("frames"), partitions_def=sessions_partitions, group_name=GROUP, code_version="2", deps=[recording],
       description="Color frames at 10 fps (FFmpeg fps filter, configurable) written as images under "
                   "out/frames/{session}/{generation}/color, with the depth frame nearest in time (within half a depth "
                   "period, else marked missing) as 16-bit PNG under .../depth. Table: frame index, "
                   "timestamps, paths, color-depth offset.")
def frames(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
           ffmpeg: FFmpegResource) -> pd.DataFrame:
    from ..lib.atomic import Generation
    from ..lib.frames import extract_frames
    from ..lib.recording import open_recording
    from ..lib.results import read_asset_table

    layout, manifest = _manifest(data_layout, context.partition_key)
    p = params.stage("ingest").frames
    out_dir = layout.asset_dir("frames", context.partition_key)
    previous = read_asset_table(layout, "frames", context.partition_key)
    gen = Generation.for_table(out_dir, previous, "color_path")
    with open_recording(manifest.recording_path(layout.root)) as rec:
        progress = progress_logger(context, "frames", rec.frame_counts.get("color", 0), every=300,
                                   unit="color frames piped to FFmpeg")
        table = extract_frames(rec, gen.dir, fps=p.fps, image_format=p.image_format, jpeg_quality=p.jpeg_quality,
                               ffmpeg_exe=ffmpeg.exe(), progress=progress)
        duration = rec.duration_s
    # the pre-generation layout (out/frames/<session>/color, depth) goes once nothing lists it
    gen.commit(table, "color_path", "depth_path", legacy=("color", "depth"))
    table.insert(0, "session", context.partition_key)
    context.add_output_metadata({
        "frames": len(table), "fps": float(p.fps), "duration_s": round(float(duration), 3),
        "depth_missing": int(table["depth_missing"].sum()),
        "median_color_depth_offset_ms": float(table["color_depth_offset_ms"].median()) if len(table) else None,
        "dir": MetadataValue.path(str(out_dir)),
    })
    return table


@asset_check(asset=frames, partitions_def=sessions_partitions, additional_ins={"recording": AssetIn("recording")},
             description="The frame count matches the recording's color span x the output fps within one frame.")
def frames_count_matches_duration(context, frames: pd.DataFrame, recording: pd.DataFrame,
                                  params: ParamsResource) -> AssetCheckResult:
    from ..lib.recording_checks import expected_output_frames

    if len(frames) == 0:
        return AssetCheckResult(passed=False, description="no frames", metadata={"frames": 0})
    src_fps = float(recording.loc[recording["kind"] == "color", "fps"].iloc[0])
    expected = expected_output_frames(frames["color_t_ns"].to_numpy(), src_fps, params.stage("ingest").frames.fps)
    passed = bool(abs(len(frames) - expected) <= 1.0)
    return AssetCheckResult(passed=passed, description=None if passed else
                            f"{len(frames)} frames, expected {expected:.1f} (source {src_fps:g} fps)",
                            metadata={"frames": len(frames), "expected": round(float(expected), 2),
                                      "source_fps": src_fps})


@asset(**asset_kwargs("marker_poses"), partitions_def=sessions_partitions, group_name=GROUP, code_version="1",
       description="ArUco markers in every 10 fps frame (cv2.aruco, sub-pixel corners) and their poses "
                   "T_cam_marker by solvePnP (IPPE square), per frame and marker: id, bone, corners, pose "
                   "(mm, color camera), RMS reprojection error, accepted (error <= max_reprojection_px).")
def marker_poses(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                 recording: pd.DataFrame, frames: pd.DataFrame) -> pd.DataFrame:
    from ..lib.markers import marker_pose_table
    from ..lib.recording import stream_intrinsics

    layout, manifest = _manifest(data_layout, context.partition_key)
    p = params.stage("ingest").marker_poses
    dictionary = p.dictionary or manifest.markers.dictionary
    size_mm = p.size_mm or manifest.markers.size_mm
    bone_of_id = {**{i: "femur" for i in manifest.markers.femur}, **{i: "tibia" for i in manifest.markers.tibia}}
    table = marker_pose_table(layout.asset_dir("frames", context.partition_key), frames,
                              stream_intrinsics(recording, "color"), dictionary=dictionary, size_mm=size_mm,
                              bone_of_id=bone_of_id, max_reprojection_px=p.max_reprojection_px,
                              corner_refinement=p.corner_refinement,
                              progress=progress_logger(context, "marker_poses", len(frames)))
    table.insert(0, "session", context.partition_key)
    per_bone = {b: int(((table["bone"] == b) & table["accepted"]).sum()) for b in ("femur", "tibia", "unknown")}
    context.add_output_metadata({
        "detections": len(table), "frames": len(frames),
        "frames_with_markers": int(table["frame_index"].nunique()) if len(table) else 0,
        "accepted_per_bone": MetadataValue.json(per_bone), "dictionary": dictionary, "size_mm": float(size_mm),
        "median_reprojection_px": float(table["reprojection_px"].median()) if len(table) else None,
    })
    return table


@asset(**asset_kwargs("inpainted_frames"), partitions_def=sessions_partitions, group_name=GROUP, code_version="1",
       description="The 10 fps frames with every detected marker plate and its pin masked (with a margin) "
                   "and filled by cv2.inpaint, under out/inpainted_frames/{session}; frames without "
                   "markers are copied unchanged. Table: frame index, path, markers, masked pixels.")
def inpainted_frames(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                     recording: pd.DataFrame, frames: pd.DataFrame, marker_poses: pd.DataFrame) -> pd.DataFrame:
    from ..lib.atomic import Generation
    from ..lib.inpaint import inpaint_frames
    from ..lib.recording import stream_intrinsics
    from ..lib.results import read_asset_table

    layout = data_layout.layout()
    p = params.stage("ingest").inpainted_frames
    out_dir = layout.asset_dir("inpainted_frames", context.partition_key)
    gen = Generation.for_table(out_dir, read_asset_table(layout, "inpainted_frames", context.partition_key), "path")
    table = inpaint_frames(layout.asset_dir("frames", context.partition_key), frames, marker_poses,
                           stream_intrinsics(recording, "color"), gen.dir, method=p.method, radius_px=p.radius_px,
                           margin_px=p.margin_px, plate_scale=p.plate_scale, pin_search_scale=p.pin_search_scale,
                           pin_max_saturation=p.pin_max_saturation,
                           progress=progress_logger(context, "inpainted_frames", len(frames)))
    gen.commit(table, "path", legacy=tuple(f.name for f in out_dir.glob("[0-9]*.png")))
    table.insert(0, "session", context.partition_key)
    context.add_output_metadata({
        "frames": len(table), "inpainted": int((~table["passthrough"]).sum()),
        "passed_through": int(table["passthrough"].sum()), "method": p.method,
        "mean_masked_px": float(table.loc[~table["passthrough"], "masked_px"].mean()) if (~table["passthrough"]).any() else 0.0,
        "dir": MetadataValue.path(str(out_dir)),
    })
    return table


@asset_check(asset=inpainted_frames, partitions_def=sessions_partitions,
             description="cv2.aruco finds no marker in any inpainted frame.")
def inpainted_frames_have_no_markers(context, inpainted_frames: pd.DataFrame, data_layout: DataLayoutResource,
                                     params: ParamsResource) -> AssetCheckResult:
    from ..lib.markers import marker_ids_in_frames

    layout, manifest = _manifest(data_layout, context.partition_key)
    dictionary = params.stage("ingest").marker_poses.dictionary or manifest.markers.dictionary
    out_dir = layout.asset_dir("inpainted_frames", context.partition_key)
    ids = marker_ids_in_frames([out_dir / r.path for r in inpainted_frames.itertuples(index=False)], dictionary)
    found = {int(i): v for i, v in zip(inpainted_frames["frame_index"], ids) if v}
    return AssetCheckResult(passed=bool(not found), severity=AssetCheckSeverity.ERROR,
                            metadata={"frames_checked": len(inpainted_frames), "frames_with_markers": len(found),
                                      "first": MetadataValue.json(dict(list(found.items())[:10]))})


assets = [recording, frames, marker_poses, inpainted_frames]
asset_checks = [recording_has_required_streams, recording_is_complete, frames_count_matches_duration,
                inpainted_frames_have_no_markers]
