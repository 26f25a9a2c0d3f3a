"""Registration stage: bone point clouds, registrations to the pre-op models, their evaluation."""

import pandas as pd
from dagster import AssetExecutionContext, MetadataValue, asset

from ._placeholder import placeholder_asset
from .ingest import _progress
from .partitions import sessions_partitions
from .resources import DataLayoutResource, ParamsResource

GROUP = "registration"
ISSUE = 6

@asset(partitions_def=sessions_partitions, group_name=GROUP, code_version="1",
       description="One femur and one tibia point cloud per frame (color camera frame, mm): depth aligned to "
                   "color (thesis eqs 3.5-3.7, z-buffered), masked by bone_masks, depth range, statistical "
                   "outlier removal, normals toward the camera; PLY under out/bone_point_clouds/<session>/"
                   "<bone>/. Table: points, mask area, reason when a cloud is too small.")
def bone_point_clouds(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                      recording: pd.DataFrame, frames: pd.DataFrame, bone_masks: pd.DataFrame) -> pd.DataFrame:
    from ..lib.pointcloud import extract_bone_clouds
    from ..lib.recording import recording_geometry

    layout = data_layout.layout()
    s = context.partition_key
    p = params.stage("registration")
    depth, color, T_color_depth, scale = recording_geometry(recording)
    total = len(bone_masks)
    table = extract_bone_clouds(layout.asset_dir("frames", s), frames, layout.asset_dir("bone_masks", s), bone_masks,
                                depth, color, T_color_depth, scale, layout.asset_dir("bone_point_clouds", s),
                                depth_range_mm=tuple(p.depth_range_mm), min_points=p.min_points,
                                progress=_progress(context, "bone_point_clouds", total, every=50))
    table.insert(0, "session", s)
    kept = table[table["path"] != ""]
    context.add_output_metadata({
        "clouds": len(kept), "frames": total,
        "clouds_per_bone": MetadataValue.json({b: int((kept["bone"] == b).sum()) for b in ("femur", "tibia")}),
        "median_points": float(kept["points"].median()) if len(kept) else 0.0,
        "skipped": MetadataValue.json(table.loc[table["path"] == "", "reason"].value_counts().head(5).to_dict()),
    })
    return table


bone_registrations = placeholder_asset(
    "bone_registrations", group=GROUP, deps=["bone_point_clouds"], issue=ISSUE,
    what="T_cam_model per frame and bone: 2 point+normal-sets global search + robust ICP.")
registration_evaluation = placeholder_asset(
    "registration_evaluation", group=GROUP, deps=["bone_registrations", "marker_poses"], issue=ISSUE,
    what="Registration accuracy per the thesis protocol (marker-relative) and against ground truth.")

assets = [bone_point_clouds, bone_registrations, registration_evaluation]
asset_checks = []
