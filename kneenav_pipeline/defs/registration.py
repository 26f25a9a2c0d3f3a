"""Registration stage: bone point clouds, registrations to the pre-op models, their evaluation."""


import pandas as pd
from dagster import AssetExecutionContext, MetadataValue, asset

from .progress import progress_logger
from .deployment import asset_kwargs
from .partitions import sessions_partitions
from .resources import DataLayoutResource, ParamsResource

GROUP = "registration"


@asset(**asset_kwargs("bone_point_clouds"), partitions_def=sessions_partitions, group_name=GROUP, code_version="3",
       description="One femur and one tibia point cloud per frame (color camera frame, mm): depth aligned to "
                   "color (thesis eqs 3.5-3.7, z-buffered; only the depth pixels that can reach the mask's box), "
                   "masked by bone_masks, depth range, 1 mm voxels, statistical outlier removal, normals toward "
                   "the camera; PLY under out/bone_point_clouds/{session}/{bone}/. Table: points, mask area, "
                   "reason when a cloud is too small.")
def bone_point_clouds(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                      recording: pd.DataFrame, frames: pd.DataFrame, bone_masks: pd.DataFrame) -> pd.DataFrame:
    from ..lib.atomic import Generation
    from ..lib.pointcloud import extract_bone_clouds
    from ..lib.recording import recording_geometry
    from ..lib.results import read_asset_table

    layout = data_layout.layout()
    s = context.partition_key
    p = params.stage("registration")
    depth, color, T_color_depth, scale = recording_geometry(recording)
    total = len(bone_masks)
    out_dir = layout.asset_dir("bone_point_clouds", s)
    gen = Generation.for_table(out_dir, read_asset_table(layout, "bone_point_clouds", s), "path")
    table = extract_bone_clouds(layout.asset_dir("frames", s), frames, layout.asset_dir("bone_masks", s), bone_masks,
                                depth, color, T_color_depth, scale, gen.dir,
                                depth_range_mm=tuple(p.depth_range_mm), min_points=p.min_points,
                                normal_radius_mm=p.normal_radius_mm, voxel_mm=p.cloud_voxel_mm,
                                progress=progress_logger(context, "bone_point_clouds", total, every=50))
    # the femur/ and tibia/ folders of the layout before generations go once nothing lists them
    gen.commit(table, "path", legacy=("femur", "tibia"))
    table.insert(0, "session", s)
    kept = table[table["path"] != ""]
    context.add_output_metadata({
        "clouds": len(kept), "frames": total,
        "clouds_per_bone": MetadataValue.json({b: int((kept["bone"] == b).sum()) for b in ("femur", "tibia")}),
        "median_points": float(kept["points"].median()) if len(kept) else 0.0,
        "skipped": MetadataValue.json(table.loc[table["path"] == "", "reason"].value_counts().head(5).to_dict()),
    })
    return table


@asset(**asset_kwargs("bone_registrations"), partitions_def=sessions_partitions, group_name=GROUP, code_version="3",
       description="T_cam_model per frame and bone: the 2 point+normal-sets global search and robust ICP, "
                   "tracked from the previous frame's pose when it succeeded. Table: success (the free-space "
                   "test against the frame's depth image), thesis_success (>= 80 % within 2 mm), the evidence, "
                   "inlier ratio, RMSE, pose, time, points, mode, failure reason, and the true "
                   "error on simulated sessions; overlays of the registered models under "
                   "out/bone_registrations/{session}/overlays.")
def bone_registrations(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                       recording: pd.DataFrame, frames: pd.DataFrame, inpainted_frames: pd.DataFrame,
                       bone_point_clouds: pd.DataFrame) -> pd.DataFrame:
    import cv2
    import numpy as np

    from ..lib.atomic import atomic_path
    from ..lib.manifest import load_manifest
    from ..lib.mesh import load_preop_meshes
    from ..lib.recording import stream_intrinsics
    from ..lib.depth_reads import aligned_depth, evidence_grid
    from ..lib.registration.session import overlay_model, params_from_stage, register_session, session_reference_points
    from ..lib.images import read_rgb
    from ..sim.evaluation import true_poses

    layout = data_layout.layout()
    s = context.partition_key
    p = params.stage("registration")
    manifest = load_manifest(layout.manifest_path(s))
    meshes = load_preop_meshes(manifest, layout.root)
    prm, conf = params_from_stage(p, recording)
    depth_path = dict(zip(frames["frame_index"].astype(int), frames["depth_path"]))
    frames_dir = layout.asset_dir("frames", s)
    grid = evidence_grid(stream_intrinsics(recording, "color"), stream_intrinsics(recording, "depth"))
    table = register_session(layout.asset_dir("bone_point_clouds", s), bone_point_clouds, meshes, prm,
                             tracking=p.tracking, truth=true_poses(layout.sim_ground_truth_dir(s), frames),
                             reference_points=session_reference_points(manifest, layout.root, meshes),
                             depth_of=lambda k: aligned_depth(frames_dir, depth_path.get(k, ""), recording, grid),
                             intrinsics=grid, confidence=conf,
                             progress=progress_logger(context, "bone_registrations", len(bone_point_clouds), every=20))
    table.insert(0, "session", s)
    # overlays for a few spread, successful frames per bone
    intr = stream_intrinsics(recording, "color")
    img_dir, out_dir = layout.asset_dir("inpainted_frames", s), layout.asset_dir("bone_registrations", s) / "overlays"
    out_dir.mkdir(parents=True, exist_ok=True)
    path_of = dict(zip(inpainted_frames["frame_index"].astype(int), inpainted_frames["path"]))
    for bone, colour in (("femur", (0, 220, 0)), ("tibia", (0, 160, 255))):
        ok = table[(table["bone"] == bone) & table["success"]]
        for r in ok.iloc[np.unique(np.linspace(0, len(ok) - 1, min(4, len(ok))).round().astype(int))].itertuples() if len(ok) else []:
            img = overlay_model(read_rgb(img_dir / path_of[int(r.frame_index)]), meshes[bone],
                                np.asarray(r.T_cam_model).reshape(4, 4), intr, colour)
            with atomic_path(out_dir / f"{bone}_{int(r.frame_index):06d}.png") as tmp:
                cv2.imwrite(str(tmp), np.ascontiguousarray(img[..., ::-1]))
    meta = {"registrations": int((table["mode"] != "none").sum()), "successful": int(table["success"].sum()),
            "thesis_successful": int(table["thesis_success"].sum())}
    for bone in ("femur", "tibia"):
        b = table[(table["bone"] == bone) & (table["mode"] != "none")]
        meta[f"{bone}_success_rate"] = float(b["success"].mean()) if len(b) else None
        meta[f"{bone}_thesis_success_rate"] = float(b["thesis_success"].mean()) if len(b) else None
        if "true_rot_err_deg" in b and b["success"].any():
            ok = b[b["success"]]
            meta[f"{bone}_true_rot_err_deg_median"] = float(ok["true_rot_err_deg"].median())
            meta[f"{bone}_true_trans_err_mm_median"] = float(ok["true_trans_err_mm"].median())
    meta["seconds_median"] = float(table.loc[table["mode"] != "none", "seconds"].median()) if meta["registrations"] else None
    meta["overlays"] = MetadataValue.path(str(out_dir))
    context.add_output_metadata(meta)
    return table


@asset(**asset_kwargs("registration_evaluation"), partitions_def=sessions_partitions, group_name=GROUP, code_version="2",
       description="Registration accuracy by the thesis protocol: successful registrations in the bone "
                   "marker's frame, T_gt = their median transform, per-frame rotation/translation error, "
                   "medians per bone (a Table 3.8-like summary in metadata) and a distribution plot; the "
                   "true error against the simulator's pose and the sensor-only floor (noise-only clouds of "
                   "the true visible surface) where the session is simulated.")
def registration_evaluation(context: AssetExecutionContext, data_layout: DataLayoutResource,
                            params: ParamsResource, recording: pd.DataFrame, frames: pd.DataFrame,
                            marker_poses: pd.DataFrame,
                            bone_registrations: pd.DataFrame) -> pd.DataFrame:
    from ..lib.manifest import load_manifest
    from ..lib.mesh import load_preop_meshes
    from ..lib.registration.evaluation import error_plot_png, marker_protocol
    from ..lib.registration.session import params_from_stage, session_reference_points
    from ..sim.evaluation import sensor_floor

    layout = data_layout.layout()
    s = context.partition_key
    manifest = load_manifest(layout.manifest_path(s))
    meshes = load_preop_meshes(manifest, layout.root)
    refs = session_reference_points(manifest, layout.root, meshes)
    table, summary = marker_protocol(bone_registrations, marker_poses, len(frames), refs)
    stage = params.stage("registration")
    floor = sensor_floor(layout.sim_ground_truth_dir(s), frames, meshes, refs, params_from_stage(stage, recording)[0],
                         stage.normal_radius_mm)
    for bone, f in floor.items():
        context.log.info(f"{s} {bone}: sensor-only floor {f}")
    if floor:
        for key in ("floor_frames", "floor_rot_err_deg_median", "floor_trans_err_mm_median"):
            summary[key] = summary["bone"].map(lambda b: floor.get(b, {}).get(key))
    table.insert(0, "session", s)
    out_dir = layout.asset_dir("registration_evaluation", s)
    out_dir.mkdir(parents=True, exist_ok=True)
    if floor:                    # simulated sessions: the result table's floor_* keys read it
        import json

        from ..lib.atomic import write_text_atomic

        write_text_atomic(out_dir / "floor.json", json.dumps(floor, indent=1))
    plot = error_plot_png(table, out_dir / "errors.png", f"{s}: registration errors (marker protocol)")
    meta = {"table": MetadataValue.md(summary.to_markdown(index=False, floatfmt=".3g")),
            "plot": MetadataValue.path(str(plot))}
    for r in summary.itertuples(index=False):
        for key in ("rot_err_deg_median", "trans_err_mm_median", "thesis_trans_err_mm_median"):
            value = getattr(r, key)
            meta[f"{r.bone}_{key}"] = None if value != value else float(value)
    context.add_output_metadata(meta)
    return table


assets = [bone_point_clouds, bone_registrations, registration_evaluation]
asset_checks = []
