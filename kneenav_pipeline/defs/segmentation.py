"""Segmentation stage: propagated labels, CV search, the final model, bone masks."""

import pandas as pd
from dagster import (AssetCheckResult, AssetCheckSeverity, AssetExecutionContext, MetadataValue, asset,
                     asset_check)

from .deployment import asset_kwargs
from .partitions import sessions_partitions
from .resources import ComputeDeviceResource, DataLayoutResource, ParamsResource

GROUP = "segmentation"


def _base(p) -> dict:
    return {"batch_size": p.batch_size, "seed": p.seed, "augment": p.augment, "roi_share": p.roi_share,
            "roi_margin": p.roi_margin, "class_weights": p.class_weights, "precision": p.train_precision}


def _training_sessions(layout):
    from ..lib.manifest import training_sessions

    return training_sessions(layout, "propagated_labels")


def _samples(layout, sessions):
    from ..lib.segmentation.stages import session_samples

    return {s: session_samples(layout, s, pd.read_parquet(layout.table_path("propagated_labels", s)),
                               pd.read_parquet(layout.table_path("inpainted_frames", s))) for s in sessions}


def _fmt(v):
    return None if v is None or v != v else round(float(v), 4)


@asset(**asset_kwargs("propagated_labels"), partitions_def=sessions_partitions, group_name=GROUP, code_version="2",
       description="Bone labels for every frame, the thesis's semi-supervised way: a model fitted to up to K "
                   "manual labels of this session (spread over time; every n-th held out), predicting the "
                   "others. PNG masks under out/propagated_labels/{session}; manual frames keep their label.")
def propagated_labels(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                      compute: ComputeDeviceResource, frames: pd.DataFrame,
                      inpainted_frames: pd.DataFrame) -> pd.DataFrame:
    from ..lib.segmentation.stages import propagate_labels
    from ..lib.segmentation.train import TrainConfig

    p = params.stage("segmentation")
    q = p.propagation
    cfg = TrainConfig(epochs=q.epochs, learning_rate=q.learning_rate, decoder_filters=q.decoder_filters,
                      input_size=tuple(q.input_size), **_base(p))
    table, summary = propagate_labels(data_layout.layout(), context.partition_key, frames, inpainted_frames, cfg,
                                      k=q.frames_per_instance, holdout_every=q.holdout_every, min_steps=q.min_steps,
                                      vgg11_weights=p.vgg11_weights, device=compute.torch_device(),
                                      log=context.log.info, runtime=p.inference_runtime)
    if "skipped" in summary:
        context.log.warning(f"{summary['skipped']}: no labels, the session is left out of training")
    table.insert(0, "session", context.partition_key)
    context.add_output_metadata({k: (_fmt(v) if isinstance(v, float) or v is None else v) for k, v in summary.items()})
    return table


@asset(**asset_kwargs("segmentation_search"), group_name=GROUP, code_version="1", deps=[propagated_labels],
       description="Leave-one-subject-out cross-validated random search over the TernausNet hyper-parameters "
                   "(epochs, learning rate, dropout, frozen encoder, decoder filters, input size) on the "
                   "train-role sessions: one row per trial, best first (the thesis's Table 3.5).")
def segmentation_search(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                        compute: ComputeDeviceResource) -> pd.DataFrame:
    from ..lib.atomic import write_parquet_atomic
    from ..lib.segmentation.search import run_search, sample_configs, summarize_search

    layout = data_layout.layout()
    p = params.stage("segmentation")
    subject_of = _training_sessions(layout)
    configs = sample_configs(p.search_space, p.trials, p.seed, _base(p))
    per_fold = run_search(_samples(layout, subject_of), subject_of, configs, vgg11_weights=p.vgg11_weights,
                          device=compute.torch_device(), log=context.log.info)
    write_parquet_atomic(per_fold, layout.tables_dir / "segmentation_search" / "per_fold.parquet")
    summary = summarize_search(per_fold)
    context.add_output_metadata({
        "trials": len(summary), "folds": int(per_fold["fold"].nunique()),
        "training_sessions": ", ".join(sorted(subject_of)),
        "best_bone_iou_mean": _fmt(summary["bone_iou_mean"].iloc[0]),
        "table": MetadataValue.md(summary.to_markdown(index=False, floatfmt=".4g")),
    })
    return summary


@asset(**asset_kwargs("segmentation_model"), group_name=GROUP, code_version="1", deps=[propagated_labels],
       description="The best configuration of the search retrained on all train-role sessions; checkpoint "
                   "(weights, config, metrics, code version, data fingerprint) in models/segmentation/{version}/.")
def segmentation_model(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
                       compute: ComputeDeviceResource, segmentation_search: pd.DataFrame) -> pd.DataFrame:
    import time

    from ..lib.atomic import remove_partial_versions
    from ..lib.segmentation.search import best_config
    from ..lib.segmentation.train import fingerprint, save_checkpoint, train_model

    layout = data_layout.layout()
    for name in remove_partial_versions(layout.model_dir("segmentation")):
        context.log.info(f"removed {name}: a half-written version of a killed training")
    p = params.stage("segmentation")
    cfg = best_config(segmentation_search, _base(p))
    subject_of = _training_sessions(layout)
    train = [x for v in _samples(layout, subject_of).values() for x in v]
    fp = fingerprint(train)
    context.log.info(f"training the final model on {len(train)} frames of {len(subject_of)} sessions: {cfg}")
    res = train_model(train, cfg, vgg11_weights=p.vgg11_weights, device=compute.torch_device(),
                      log=lambda m: context.log.info(m) if "step" not in m else None)
    version = f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{fp[:8]}"
    folder = save_checkpoint(layout.model_dir("segmentation", version), res.model, cfg,
                             metrics={"history": res.history, "search_best": segmentation_search.iloc[0].to_dict()},
                             data_fingerprint=fp, extra={"sessions": sorted(subject_of)})
    context.add_output_metadata({"version": version, "path": MetadataValue.path(str(folder)),
                                 "frames": len(train), "train_seconds": round(res.seconds, 1),
                                 "final_loss": _fmt(res.history[-1]["loss"])})
    return pd.DataFrame([{"version": version, "path": str(folder), "frames": len(train), "data_fingerprint": fp,
                          "config": str(cfg.to_dict()), "train_seconds": res.seconds,
                          "final_loss": res.history[-1]["loss"]}])


@asset(**asset_kwargs("bone_masks"), partitions_def=sessions_partitions, group_name=GROUP, code_version="1", deps=[segmentation_model],
       description="Per-frame 3-class bone masks (0 background, 1 femur, 2 tibia) from the current segmentation "
                   "model, PNG under out/bone_masks/{session}, with per-frame stats, IoU/Dice against the "
                   "simulator truth or the manual labels, overlays and a box plot.")
def bone_masks(context: AssetExecutionContext, data_layout: DataLayoutResource, params: ParamsResource,
               compute: ComputeDeviceResource, frames: pd.DataFrame, inpainted_frames: pd.DataFrame) -> pd.DataFrame:
    from ..lib.discovery import latest_model_version
    from ..lib.errors import InputError
    from ..lib.segmentation.stages import predict_bone_masks
    from ..lib.segmentation.train import load_checkpoint

    layout = data_layout.layout()
    version = latest_model_version(layout, "segmentation")
    if version is None:
        raise InputError(f"no segmentation model under {layout.model_dir('segmentation')}: materialize "
                         f"segmentation_model first")
    model, cfg, _ = load_checkpoint(layout.model_dir("segmentation", version), compute.torch_device())
    table = predict_bone_masks(layout, context.partition_key, frames, inpainted_frames, model, cfg,
                               overlays=params.stage("segmentation").overlays, log=context.log.info,
                               runtime=params.stage("segmentation").inference_runtime)
    table.insert(0, "session", context.partition_key)
    table["model_version"] = version
    meta = {"frames": len(table), "model_version": version,
            "frames_without_bone": int(((table["femur_px"] == 0) & (table["tibia_px"] == 0)).sum())}
    for b in ("femur", "tibia"):
        if f"iou_{b}" in table:
            meta[f"{b}_iou_median"] = _fmt(table[f"iou_{b}"].median())
            meta[f"{b}_dice_median"] = _fmt(table[f"dice_{b}"].median())
    out_dir = layout.asset_dir("bone_masks", context.partition_key)
    if (out_dir / "metrics.png").exists():
        meta["box_plot"] = MetadataValue.path(str(out_dir / "metrics.png"))
    context.add_output_metadata(meta)
    return table


@asset_check(asset=bone_masks, partitions_def=sessions_partitions,
             description="Every frame has a mask, and bone is found in at least half of the frames.")
def bone_masks_cover_the_session(bone_masks: pd.DataFrame) -> AssetCheckResult:
    with_bone = int(((bone_masks["femur_px"] > 0) | (bone_masks["tibia_px"] > 0)).sum())
    return AssetCheckResult(passed=bool(len(bone_masks) > 0 and with_bone >= 0.5 * len(bone_masks)),
                            severity=AssetCheckSeverity.WARN,
                            metadata={"frames": len(bone_masks), "frames_with_bone": with_bone})


assets = [propagated_labels, segmentation_search, segmentation_model, bone_masks]
asset_checks = [bone_masks_cover_the_session]
