"""Jobs, the ``new_recordings`` sensor and the ``reprocess_sessions`` schedule.

``KNEENAV_SENSOR_INTERVAL_S`` sets how often the sensor looks at ``raw/`` (default 30 s) and
``KNEENAV_REPROCESS_CRON`` the schedule's cron (default nightly at 02:00).
"""

import os

from dagster import (AssetSelection, DefaultScheduleStatus, DefaultSensorStatus, RunRequest, RunsFilter,
                     ScheduleEvaluationContext, SensorEvaluationContext, SensorResult, SkipReason,
                     define_asset_job, schedule, sensor)

from ..lib.discovery import ScanState, latest_model_version, scan_recordings, stale_sessions
from .partitions import sessions_partitions
from .resources import DataLayoutResource

PER_SESSION_ASSETS = [
    "recording", "frames", "marker_poses", "inpainted_frames", "propagated_labels", "bone_masks",
    "bone_point_clouds", "bone_registrations", "registration_evaluation", "landmark_labels",
    "landmark_predictions", "session_report", "slicer_export",
]
INGEST_ASSETS = ["recording", "frames", "marker_poses", "inpainted_frames"]
INFERENCE_ASSETS = ["bone_masks", "bone_point_clouds", "bone_registrations", "registration_evaluation",
                    "landmark_predictions", "session_report", "slicer_export"]
TRAINING_ASSETS = ["segmentation_search", "segmentation_model", "landmark_model"]

session_job = define_asset_job(
    "session_job", selection=AssetSelection.assets(*PER_SESSION_ASSETS),
    description="Every per-session asset for one session (the models are read, not trained).")
ingest_job = define_asset_job(
    "ingest_job", selection=AssetSelection.assets(*INGEST_ASSETS),
    description="Ingest one session: recording facts, 10 fps frames, marker poses, marker-free frames.")
inference_job = define_asset_job(
    "inference_job", selection=AssetSelection.assets(*INFERENCE_ASSETS),
    description="Re-run inference, registration, landmarks and the report for one session.")
training_job = define_asset_job(
    "training_job", selection=AssetSelection.assets(*TRAINING_ASSETS),
    description="Search and train the segmentation model, then the landmark models (a new version each).")


SENSOR_INTERVAL_S = int(os.environ.get("KNEENAV_SENSOR_INTERVAL_S", "30"))


@sensor(job=session_job, minimum_interval_seconds=SENSOR_INTERVAL_S, default_status=DefaultSensorStatus.RUNNING,
        description="Adds a `sessions` partition and requests its run for each new recording in "
                    "raw/ that has a manifest and has stopped growing.")
def new_recordings(context: SensorEvaluationContext, data_layout: DataLayoutResource):
    result = scan_recordings(data_layout.layout(), ScanState.from_json(context.cursor))
    for path, reason in result.skipped:
        context.log.info(f"skipping {path}: {reason}")
    for path, reason in result.waiting:
        context.log.info(f"waiting for {path}: {reason}")
    known = set(context.instance.get_dynamic_partitions(sessions_partitions.name))
    new_keys = sorted({key for key, _ in result.ready} - known)
    run_requests = [
        RunRequest(partition_key=key, run_key=f"{key}:{result.state.fired[key][0]}:{result.state.fired[key][1]}",
                   tags={"kneenav/recording": str(path)})
        for key, path in result.ready
    ]
    if not run_requests:
        reasons = [f"{p.name}: {r}" for p, r in result.skipped + result.waiting]
        return SensorResult(skip_reason=SkipReason("; ".join(reasons) or "no new recordings"),
                            cursor=result.state.to_json())
    return SensorResult(run_requests=run_requests,
                        dynamic_partitions_requests=[sessions_partitions.build_add_request(new_keys)] if new_keys else [],
                        cursor=result.state.to_json())


REPROCESS_CRON = os.environ.get("KNEENAV_REPROCESS_CRON", "0 2 * * *")


@schedule(job=inference_job, cron_schedule=REPROCESS_CRON, default_status=DefaultScheduleStatus.RUNNING,
          description="Re-runs inference, registration, landmarks and reports for every session whose masks or "
                      "landmark predictions came from an older model version than the newest one "
                      "(one run per session and version; cron from $KNEENAV_REPROCESS_CRON, default nightly).")
def reprocess_sessions(context: ScheduleEvaluationContext, data_layout: DataLayoutResource):
    layout = data_layout.layout()
    seg = latest_model_version(layout, "segmentation")
    if seg is None:
        return SkipReason(f"no segmentation model version under {layout.model_dir('segmentation')} yet")
    lm = latest_model_version(layout, "landmarks")
    lm_name = lm or "none"
    keys = sorted(context.instance.get_dynamic_partitions(sessions_partitions.name))
    if not keys:
        return SkipReason("no sessions registered")
    stale = stale_sessions(layout, keys, seg, lm)
    if not stale:
        return SkipReason(f"all {len(keys)} sessions are up to date (segmentation {seg}, landmarks {lm_name})")
    # The run key names the model versions: each session runs once per new version. A schedule
    # dedupes run keys only within one tick, so the runs already requested (queued, running or
    # done, by any earlier tick) are looked up by their run key.
    requests = []
    for k, why in stale.items():
        run_key = f"{k}@seg={seg},lm={lm_name}"
        if context.instance.get_run_records(RunsFilter(tags={"dagster/run_key": run_key}), limit=1):
            continue
        requests.append(RunRequest(partition_key=k, run_key=run_key,
                                   tags={"kneenav/segmentation_model": seg, "kneenav/landmark_model": lm_name,
                                         "kneenav/reason": why}))
    if not requests:
        return SkipReason(f"the {len(stale)} stale sessions already have their reprocessing runs "
                          f"(segmentation {seg}, landmarks {lm_name})")
    return requests


jobs = [session_job, ingest_job, inference_job, training_job]
sensors = [new_recordings]
schedules = [reprocess_sessions]
