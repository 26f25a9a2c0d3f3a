"""Automatic processing for real: ``kneenav daemon`` (the Dagster daemon) on a temporary instance.

A recording dropped into ``raw/`` with its manifest makes the ``new_recordings`` sensor add the
session and run ``session_job``; a new segmentation model version makes the ``reprocess_sessions``
schedule (cron every minute here) re-run inference for the sessions made with the old version.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import pandas as pd
import yaml

from kneenav_pipeline.lib.discovery import latest_model_version
from kneenav_pipeline.lib.layout import DataLayout
from tests.conftest import copy_root, kneenav_env
from tests.operating.conftest import kneenav_dagster, run_failure, wait_for

# Runs in every CI run: about 2.5 minutes on 2 cores beyond the shared ci cohort (a 1 s session run,
# a one-epoch training, the first reprocessing run; the schedule's cron ticks once a minute).

NEW = "s04"


def _drop_new_session(layout: DataLayout, like: str, key: str) -> None:
    """A new session arrives: its recording copied into raw/ in two parts (still being written when
    the sensor first looks), then its manifest. The recording is ``like``'s, under a new key."""
    src = layout.raw_dir / f"{like}.bag"
    data = src.read_bytes()
    dst = layout.raw_dir / f"{key}.bag"
    manifest = yaml.safe_load(layout.manifest_path(like).read_text())
    manifest.update(session=key, recording=f"raw/{key}.bag")
    shutil.copytree(layout.sim_ground_truth_dir(like).parent, layout.sim_ground_truth_dir(key).parent)
    with open(dst, "wb") as f:
        f.write(data[: len(data) // 2])
        f.flush()
        time.sleep(2)
        f.write(data[len(data) // 2:])
    tmp = layout.manifest_path(key).with_suffix(".yaml.tmp")
    tmp.write_text(yaml.safe_dump(manifest))
    tmp.rename(layout.manifest_path(key))


def _finished(instance, job: str, partition: str, after: float = 0.0):
    from dagster import DagsterRunStatus, RunsFilter

    runs = instance.get_runs(RunsFilter(job_name=job, tags={"dagster/partition": partition},
                                        statuses=[DagsterRunStatus.SUCCESS, DagsterRunStatus.FAILURE,
                                                  DagsterRunStatus.CANCELED]))
    return [r for r in runs if instance.get_run_record_by_id(r.run_id).create_timestamp.timestamp() >= after]


def test_daemon_runs_new_recordings_and_reprocesses_on_a_new_model(ci_cohort_materialized, tmp_path, artifacts_dir):
    from dagster import DagsterRunStatus, RunsFilter

    root = copy_root(ci_cohort_materialized, tmp_path / "data")
    layout = DataLayout(root)
    old_version = latest_model_version(layout, "segmentation")
    log = artifacts_dir / "kneenav_daemon.log"
    with kneenav_dagster(root, "daemon", log, KNEENAV_REPROCESS_CRON="* * * * *",
                         KNEENAV_SENSOR_INTERVAL_S="2") as (_, instance):
        t_drop = time.time()
        _drop_new_session(layout, "s03", NEW)

        # 1. the sensor adds the partition and runs the whole session
        wait_for(lambda: NEW in instance.get_dynamic_partitions("sessions"), 180, f"the sensor to add {NEW}")
        run = wait_for(lambda: _finished(instance, "session_job", NEW), 480, f"session_job for {NEW}")[0]
        assert run.status == DagsterRunStatus.SUCCESS, f"session_job failed: {run_failure(instance, run.run_id)}"
        assert run.tags["kneenav/recording"].endswith(f"{NEW}.bag")
        masks = pd.read_parquet(layout.table_path("bone_masks", NEW))
        assert (masks["model_version"] == old_version).all()
        assert layout.asset_dir("session_report", NEW).joinpath("report.html").is_file()
        # the sessions already ingested from the same files were not re-run
        others = instance.get_runs(RunsFilter(job_name="session_job", created_after=None))
        assert {r.tags.get("dagster/partition") for r in others} == {NEW}
        print(f"sensor: {NEW} ingested and processed {time.time() - t_drop:.0f} s after the drop")

        # 2. a new segmentation model version: the schedule reprocesses the sessions of the old one
        t_train = time.time()
        proc = subprocess.run([sys.executable, "-m", "kneenav_pipeline", "--data", str(root), "materialize",
                               "--select", "segmentation_model"], capture_output=True, text=True,
                              env=kneenav_env(KNEENAV_PRESET="ci"), timeout=600)
        assert proc.returncode == 0, (proc.stdout + proc.stderr)[-2000:]
        new_version = latest_model_version(layout, "segmentation")
        assert new_version != old_version

        def reprocess_runs():
            runs = instance.get_runs(RunsFilter(job_name="inference_job",
                                                tags={"kneenav/segmentation_model": new_version}))
            return runs if len(runs) == 4 else None

        runs = wait_for(reprocess_runs, 150, "the schedule to request one inference run per session")
        assert {r.tags["dagster/partition"] for r in runs} == {"s01", "s02", "s03", NEW}
        assert all(r.tags["kneenav/reason"] == f"segmentation model {old_version} -> {new_version}" for r in runs)
        # runs queue one at a time (dagster.yaml): wait for the first to finish and check its output
        done = wait_for(lambda: [r for r in instance.get_runs(RunsFilter(
            job_name="inference_job", tags={"kneenav/segmentation_model": new_version},
            statuses=[DagsterRunStatus.SUCCESS, DagsterRunStatus.FAILURE]))], 300, "a reprocessing run")[0]
        assert done.status == DagsterRunStatus.SUCCESS, f"inference_job failed: {run_failure(instance, done.run_id)}"
        key = done.tags["dagster/partition"]
        assert (pd.read_parquet(layout.table_path("bone_masks", key))["model_version"] == new_version).all()
        # later ticks, while the other runs wait in the queue, request nothing twice
        again = instance.get_runs(RunsFilter(job_name="inference_job", tags={"kneenav/segmentation_model": new_version}))
        assert len(again) == 4, [r.tags["dagster/partition"] for r in again]
        print(f"schedule: {key} reprocessed with {new_version} {time.time() - t_train:.0f} s after training began")
