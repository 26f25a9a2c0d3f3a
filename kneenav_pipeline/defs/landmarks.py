"""Landmark stage: labels, per-landmark U-Nets, predictions and the geometric alternative."""

import pandas as pd
from dagster import AssetCheckResult, AssetCheckSeverity, AssetExecutionContext, MetadataValue, asset, asset_check

from .deployment import asset_kwargs
from .partitions import sessions_partitions
from .progress import progress_logger
from .resources import ComputeDeviceResource, DataLayoutResource, ParamsResource

GROUP = "landmarks"


def _label_params(p):
    from ..lib.landmarks.labels import LabelParams

    return LabelParams(band_width_px=p.band_width_px, disc_radius_px=p.disc_radius_px,
                       depth_tol_mm=p.depth_tolerance_mm, line_step_mm=p.line_step_mm, pose=p.pose)


@asset(**asset_kwargs("landmark_labels"), partitions_def=sessions_partitions, group_name=GROUP, code_version="1",
       description="Model-frame landmarks (the manifest's landmark file) projected into every frame with the "
                   "tracked bone marker and the model-to-anatomy registration (median registration in the marker "
                   "frame), kept where they lie on visible bone (bone label and depth test), rasterized as bands "
                   "(lines) or discs (points): 16-bit PNG bit masks under out/landmark_labels/{session}; table of "
                   "2D geometry and visibility per frame and landmark, and the simulator's reference where simulated.")
def landmark_labels(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                    recording: pd.DataFrame, frames: pd.DataFrame, marker_poses: pd.DataFrame,
                    propagated_labels: pd.DataFrame, bone_registrations: pd.DataFrame) -> pd.DataFrame:
    from ..lib.landmarks.stages import label_session

    s = context.partition_key
    table, summary = label_session(data_layout.layout(), s, recording=recording, frames=frames,
                                   propagated_labels=propagated_labels, marker_poses=marker_poses,
                                   bone_registrations=bone_registrations,
                                   params=_label_params(params.stage("landmarks")),
                                   progress=progress_logger(context, "landmark_labels", len(frames), every=20))
    table.insert(0, "session", s)
    context.add_output_metadata({k: MetadataValue.json(v) if isinstance(v, dict) else v for k, v in summary.items()})
    return table


def _session_tables(layout, sessions) -> dict:
    """{session: (landmark_labels, inpainted_frames, propagated_labels)}, read once per asset run."""
    t = lambda a, s: pd.read_parquet(layout.table_path(a, s))  # noqa: E731
    return {s: (t("landmark_labels", s), t("inpainted_frames", s), t("propagated_labels", s)) for s in sessions}


def _samples(layout, tables: dict, key: str) -> dict:
    from ..lib.landmarks.stages import training_samples

    return {s: training_samples(layout, s, labels, inpainted, key, propagated)
            for s, (labels, inpainted, propagated) in tables.items()}


@asset(**asset_kwargs("landmark_model"), group_name=GROUP, code_version="1", deps=[landmark_labels],
       description="One binary U-Net (sigmoid; TernausNet code of the segmentation stage) per landmark, trained on "
                   "the train-role sessions with the best configuration of a leave-one-subject-out search on the "
                   "search landmark (Whiteside's line by default); checkpoints in models/landmarks/{version}/. "
                   "Table: one row per landmark (trained, or the reason it was not).")
def landmark_model(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                   compute: ComputeDeviceResource) -> pd.DataFrame:
    import time

    from ..lib.atomic import remove_partial_versions, write_parquet_atomic
    from ..lib.errors import InputError
    from ..lib.landmarks.stages import landmark_list
    from ..lib.landmarks.training import landmark_config, summarize_landmark_search, train_landmark_models
    from ..lib.manifest import training_sessions
    from ..lib.segmentation.search import best_config, run_search, sample_configs
    from ..lib.segmentation.train import fingerprint

    layout = data_layout.layout()
    for name in remove_partial_versions(layout.model_dir("landmarks")):
        context.log.info(f"removed {name}: a half-written version of a killed training")
    p = params.stage("landmarks")
    vgg = params.stage("segmentation").vgg11_weights
    subject_of = training_sessions(layout, "landmark_labels")
    if not subject_of:
        raise InputError("no train-role session has landmark_labels: materialize landmark_labels first")
    base = {"batch_size": p.batch_size, "seed": p.seed, "augment": p.augment}
    tables = _session_tables(layout, subject_of)
    kinds = {lm.key: lm.kind for lm in landmark_list(next(iter(tables.values()))[0])}
    keys = list(kinds)
    if p.search_landmark not in keys:
        raise InputError(f"search landmark {p.search_landmark!r} is not among the landmarks {keys}")
    configs = sample_configs(p.search_space, p.trials, p.seed, base, head="sigmoid", num_classes=1)
    per_fold = run_search(_samples(layout, tables, p.search_landmark), subject_of, configs, vgg11_weights=vgg,
                          device=compute.torch_device(), log=context.log.info)
    write_parquet_atomic(per_fold, layout.tables_dir / "landmark_model" / "search_per_fold.parquet")
    summary = summarize_landmark_search(per_fold)
    cfg = landmark_config(best_config(summary, base))
    samples = {}
    for key in keys:
        per_session = _samples(layout, tables, key)
        samples[key] = [x for s in sorted(per_session) for x in per_session[s]]
    fp = fingerprint([x for v in samples.values() for x in v[:1]])[:8]
    version = f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{fp}"
    folder = layout.model_dir("landmarks", version)
    index = train_landmark_models(samples, cfg, folder, min_visible_frames=p.min_visible_frames, vgg11_weights=vgg,
                                  device=compute.torch_device(), log=context.log.info, kinds=kinds,
                                  extra={"sessions": sorted(subject_of), "search_best": summary.iloc[0].to_dict()})
    rows = [{"landmark": k, "trained": k in index["models"], "reason": index["skipped"].get(k, ""),
             "frames": index["models"].get(k, {}).get("frames", len(samples[k])),
             "positive_frames": index["models"].get(k, {}).get("positive_frames"),
             "train_seconds": index["models"].get(k, {}).get("train_seconds"), "version": version,
             "path": str(folder)} for k in keys]
    context.add_output_metadata({
        "version": version, "path": MetadataValue.path(str(folder)), "models": len(index["models"]),
        "skipped": MetadataValue.json(index["skipped"]),
        "search": MetadataValue.md(summary.to_markdown(index=False, floatfmt=".4g")),
        "config": MetadataValue.json(cfg.to_dict())})
    return pd.DataFrame(rows)


@asset(**asset_kwargs("landmark_predictions"), partitions_def=sessions_partitions, group_name=GROUP, code_version="1", deps=[landmark_model],
       description="Landmarks predicted per frame by the U-Nets (weighted TLS line on the largest component; "
                   "centroid for points) and by the geometric alternative (model-frame landmark projected with the "
                   "frame's registration), plus each observer where the landmark file has several; errors against "
                   "the simulator's projection (simulated sessions) or the landmark labels: line endpoint distance "
                   "(px) and angle, point distance (px, and mm on the bone surface). Overlays and a box plot "
                   "under out/landmark_predictions/{session}.")
def landmark_predictions(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                         compute: ComputeDeviceResource, recording: pd.DataFrame, frames: pd.DataFrame,
                         inpainted_frames: pd.DataFrame, landmark_labels: pd.DataFrame,
                         bone_registrations: pd.DataFrame) -> pd.DataFrame:
    import numpy as np

    from ..lib.discovery import latest_model_version
    from ..lib.errors import InputError
    from ..lib.landmarks.evaluation import error_boxplot_png, overlay_png, predict_session, summarize_predictions
    from ..lib.landmarks.stages import session_landmarks
    from ..lib.pointcloud import aligned_depth
    from ..lib.landmarks.training import load_landmark_models
    from ..lib.recording import stream_intrinsics
    from ..lib.images import read_rgb

    layout = data_layout.layout()
    s = context.partition_key
    p = params.stage("landmarks")
    version = latest_model_version(layout, "landmarks")
    if version is None:
        raise InputError(f"no landmark model under {layout.model_dir('landmarks')}: materialize landmark_model first")
    models, index = load_landmark_models(layout.model_dir("landmarks", version), compute.torch_device())
    _, landmarks, _ = session_landmarks(layout, s)
    img_dir = layout.asset_dir("inpainted_frames", s)
    images = {int(r.frame_index): img_dir / r.path for r in inpainted_frames.itertuples(index=False)}
    depth_path = dict(zip(frames["frame_index"].astype(int), frames["depth_path"]))
    frames_dir = layout.asset_dir("frames", s)
    table, drawn = predict_session(
        labels_table=landmark_labels, landmarks=landmarks, images=images, models=models,
        depth_of=lambda i: aligned_depth(frames_dir, depth_path.get(i, ""), recording),
        registrations=bone_registrations, intr=stream_intrinsics(recording, "color"), threshold=p.threshold,
        log=lambda m: context.log.info(f"landmark_predictions: {m}"))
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
    meta = {"model_version": version, "rows": len(table), "models": len(models),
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
