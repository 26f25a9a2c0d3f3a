"""Landmark stage: labels, per-landmark U-Nets, predictions and the geometric alternative."""

import pandas as pd
from dagster import AssetCheckResult, AssetCheckSeverity, AssetExecutionContext, MetadataValue, asset, asset_check

from .deployment import asset_kwargs
from .partitions import sessions_partitions
from .progress import progress_logger
from .resources import ComputeDeviceResource, DataLayoutResource, ParamsResource

GROUP = "landmarks"


@asset(**asset_kwargs("landmark_labels"), partitions_def=sessions_partitions, group_name=GROUP, code_version="3",
       description="Model-frame landmarks (the manifest's landmark file) projected into every frame with the "
                   "tracked bone marker and the model-to-anatomy registration (median registration in the marker "
                   "frame), kept where they lie on visible bone (bone label, the mesh's own front surface and the "
                   "depth test with the pose's depth offset out; a marker pose the depth contradicts labels "
                   "nothing), rasterized as bands "
                   "(lines) or discs (points): 16-bit PNG bit masks under out/landmark_labels/{session}; table of "
                   "2D geometry and visibility per frame and landmark, and the simulator's reference where simulated.")
def landmark_labels(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                    recording: pd.DataFrame, frames: pd.DataFrame, marker_poses: pd.DataFrame,
                    propagated_labels: pd.DataFrame, bone_registrations: pd.DataFrame) -> pd.DataFrame:
    from ..lib.landmarks.labels import LabelParams
    from ..lib.landmarks.stages import label_session

    s = context.partition_key
    table, summary = label_session(data_layout.layout(), s, recording=recording, frames=frames,
                                   propagated_labels=propagated_labels, marker_poses=marker_poses,
                                   bone_registrations=bone_registrations,
                                   params=LabelParams.from_stage(params.stage("landmarks")),
                                   progress=progress_logger(context, "landmark_labels", len(frames), every=20))
    table.insert(0, "session", s)
    context.add_output_metadata({k: MetadataValue.json(v) if isinstance(v, dict) else v for k, v in summary.items()})
    return table


@asset(**asset_kwargs("landmark_model"), group_name=GROUP, code_version="2", deps=[landmark_labels],
       description="The landmark networks, trained on the train-role sessions by the configured method: heatmap "
                   "(one network for the knee, a soft-argmax channel per landmark end, on the knee crop) or binary (the "
                   "thesis's sigmoid U-Net per landmark, configured by a leave-one-subject-out search on the search "
                   "landmark); checkpoints in models/landmarks/{version}/. Table: one row per landmark (trained, or "
                   "the reason it was not).")
def landmark_model(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                   compute: ComputeDeviceResource) -> pd.DataFrame:
    from ..lib.atomic import remove_partial_versions, write_parquet_atomic
    from ..lib.landmarks.version import train_landmark_version
    from ..lib.manifest import training_sessions

    layout = data_layout.layout()
    for name in remove_partial_versions(layout.model_dir("landmarks")):
        context.log.info(f"removed {name}: a half-written version of a killed training")
    p = params.stage("landmarks")
    trained = train_landmark_version(layout, training_sessions(layout, "landmark_labels"), p,
                                     vgg11_weights=params.stage("segmentation").vgg11_weights,
                                     device=compute.torch_device(), log=context.log.info)
    meta = {"version": trained.version, "method": p.method, "path": MetadataValue.path(str(trained.folder)),
            "models": len(trained.index["models"]), "skipped": MetadataValue.json(trained.index["skipped"]),
            "train_seconds": round(trained.seconds, 1), "config": MetadataValue.json(trained.index["config"])}
    if trained.per_fold is not None:
        write_parquet_atomic(trained.per_fold, layout.tables_dir / "landmark_model" / "search_per_fold.parquet")
        meta["search"] = MetadataValue.md(trained.search.to_markdown(index=False, floatfmt=".4g"))
    context.add_output_metadata(meta)
    return pd.DataFrame(trained.rows)


@asset(**asset_kwargs("landmark_predictions"), partitions_def=sessions_partitions, group_name=GROUP, code_version="2", deps=[landmark_model],
       description="Landmarks predicted per frame by the landmark networks (heatmap: peak and heat-weighted "
                   "line on the knee crop; binary: weighted TLS line on the largest component, centroid for points) and by the geometric alternative (model-frame landmark projected with the "
                   "frame's registration), plus each observer where the landmark file has several; errors against "
                   "the simulator's projection (simulated sessions) or the landmark labels: line endpoint distance "
                   "(px) and angle, point distance (px, and mm on the bone surface). Overlays and a box plot "
                   "under out/landmark_predictions/{session}.")
def landmark_predictions(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                         compute: ComputeDeviceResource, recording: pd.DataFrame, frames: pd.DataFrame,
                         inpainted_frames: pd.DataFrame, landmark_labels: pd.DataFrame,
                         bone_registrations: pd.DataFrame, bone_masks: pd.DataFrame) -> pd.DataFrame:
    import numpy as np

    from ..lib.discovery import latest_model_version
    from ..lib.errors import InputError
    from ..lib.images import read_rgb
    from ..lib.landmarks.evaluation import error_boxplot_png, overlay_png, summarize_predictions
    from ..lib.landmarks.models import load_landmark_models, reading_options
    from ..lib.landmarks.stages import predict_landmarks

    layout = data_layout.layout()
    s = context.partition_key
    p = params.stage("landmarks")
    version = latest_model_version(layout, "landmarks")
    if version is None:
        raise InputError(f"no landmark model under {layout.model_dir('landmarks')}: materialize landmark_model first")
    models = load_landmark_models(layout.model_dir("landmarks", version), compute.torch_device(), **reading_options(p))
    table, drawn, images = predict_landmarks(
        layout, s, models, recording=recording, frames=frames, inpainted_frames=inpainted_frames,
        landmark_labels=landmark_labels, bone_registrations=bone_registrations, bone_masks=bone_masks,
        fusion=p.fusion, log=lambda m: context.log.info(f"landmark_predictions: {m}"))
    table.insert(0, "session", s)
    table["model_version"] = version
    out_dir = layout.asset_dir("landmark_predictions", s)
    (out_dir / "overlays").mkdir(parents=True, exist_ok=True)
    richest = sorted(drawn, key=lambda i: -len(drawn[i]))[: p.overlays]
    for i in sorted(richest):
        overlay_png(read_rgb(images[i]), drawn[i], out_dir / "overlays" / f"{i:06d}.png")
    summary = summarize_predictions(table)
    plot = error_boxplot_png(table, out_dir / "errors.png", f"{s}: landmark errors vs {table['reference'].iloc[0]}"
                             if len(table) else s)
    meta = {"model_version": version, "method": models.method, "rows": len(table), "models": len(models),
            "table": MetadataValue.md(summary.to_markdown(index=False, floatfmt=".3g") if len(summary) else "no scored frames"),
            "overlays": MetadataValue.path(str(out_dir / "overlays"))}
    if plot:
        meta["plot"] = MetadataValue.path(str(plot))
    for method in ("dl", "geometric"):
        sel = summary[summary["method"] == method] if len(summary) else summary
        if len(sel) and sel["err_px_median"].notna().any():
            meta[f"{method}_err_px_median_of_medians"] = float(np.nanmedian(sel["err_px_median"]))
    context.add_output_metadata(meta)
    return table


@asset_check(asset=landmark_labels, partitions_def=sessions_partitions,
             description="Every frame has a row per landmark, some landmark is labelled in at least one frame, and "
                         "on simulated sessions the labels lie within 5 px (median) of the simulator's projection.")
def landmark_labels_are_usable(landmark_labels: pd.DataFrame) -> AssetCheckResult:
    per_frame = landmark_labels.groupby("frame_index").size()
    visible = int(landmark_labels["visible"].sum())
    err = landmark_labels["label_err_px"].median() if "label_err_px" in landmark_labels else None
    ok = bool(per_frame.nunique() == 1 and visible > 0 and (err is None or err != err or err <= 5.0))
    return AssetCheckResult(passed=ok, severity=AssetCheckSeverity.WARN,
                            metadata={"frames": int(len(per_frame)), "visible_labels": visible,
                                      "label_err_px_median": None if err is None or err != err else float(err)})


assets = [landmark_labels, landmark_model, landmark_predictions]
asset_checks = [landmark_labels_are_usable]
