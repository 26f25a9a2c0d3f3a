import os
import time

from dagster import build_schedule_context, build_sensor_context

from kneenav_pipeline.defs.automation import new_recordings, reprocess_sessions
from kneenav_pipeline.defs.resources import DataLayoutResource


def _tick(instance, layout, cursor):
    ctx = build_sensor_context(instance=instance, cursor=cursor,
                               resources={"data_layout": DataLayoutResource(root=str(layout.root))})
    return new_recordings(ctx)


def test_sensor_adds_partition_once_for_stable_recording_with_manifest(layout, write_session, dagster_instance):
    write_session("s01")
    (layout.raw_dir / "orphan.bag").write_bytes(b"\0" * 10)

    first = _tick(dagster_instance, layout, None)       # first sight: size not yet known to be stable
    assert not first.run_requests
    assert "orphan.bag: no manifest" in first.skip_reason.skip_message
    assert "s01.bag: size or mtime changed" in first.skip_reason.skip_message

    second = _tick(dagster_instance, layout, first.cursor)
    assert [r.partition_key for r in second.run_requests] == ["s01"]
    assert second.dynamic_partitions_requests[0].partition_keys == ["s01"]
    assert second.dynamic_partitions_requests[0].partitions_def_name == "sessions"

    dagster_instance.add_dynamic_partitions("sessions", ["s01"])
    third = _tick(dagster_instance, layout, second.cursor)
    assert not third.run_requests                      # does not fire twice
    assert "orphan.bag: no manifest" in third.skip_reason.skip_message


def test_sensor_waits_while_file_grows_and_refires_on_change(layout, write_session, dagster_instance):
    write_session("s02")
    cur = _tick(dagster_instance, layout, None).cursor
    rec = layout.raw_dir / "s02.bag"
    with open(rec, "ab") as f:                          # still being written
        f.write(b"\1" * 100)
    grown = _tick(dagster_instance, layout, cur)
    assert not grown.run_requests
    fired = _tick(dagster_instance, layout, grown.cursor)
    assert [r.partition_key for r in fired.run_requests] == ["s02"]
    # the recording is replaced: once stable again, the session is re-ingested
    rec.write_bytes(b"\2" * 500)
    os.utime(rec, ns=(time.time_ns(), time.time_ns() + 10**9))
    waiting = _tick(dagster_instance, layout, fired.cursor)
    assert not waiting.run_requests
    again = _tick(dagster_instance, layout, waiting.cursor)
    assert [r.partition_key for r in again.run_requests] == ["s02"]
    assert again.run_requests[0].run_key != fired.run_requests[0].run_key


def test_reprocess_schedule_runs_each_session_once_per_model_version(layout, dagster_instance):
    import pandas as pd

    res = {"data_layout": DataLayoutResource(root=str(layout.root))}

    def tick():
        return reprocess_sessions(build_schedule_context(instance=dagster_instance, resources=res))

    def masks_made_with(key, version):
        layout.table_path("bone_masks", key).parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame({"frame_index": [0, 1], "model_version": [version] * 2}).to_parquet(
            layout.table_path("bone_masks", key))

    dagster_instance.add_dynamic_partitions("sessions", ["s01", "s02", "s03"])
    assert "no segmentation model version" in tick().skip_message
    (layout.model_dir("segmentation", "v0001")).mkdir(parents=True)
    masks_made_with("s01", "v0001")
    masks_made_with("s02", "v0001")                  # s03 never processed: the sensor's job, not ours
    assert "all 3 sessions are up to date" in tick().skip_message
    (layout.model_dir("segmentation", "v0002")).mkdir(parents=True)
    reqs = tick()
    assert [r.partition_key for r in reqs] == ["s01", "s02"]
    assert reqs[0].run_key == "s01@seg=v0002,lm=none"
    assert reqs[0].tags["kneenav/reason"] == "segmentation model v0001 -> v0002"
    masks_made_with("s01", "v0002")                  # s01 reprocessed: only s02 is left
    assert [r.partition_key for r in tick()] == ["s02"]
    masks_made_with("s02", "v0002")
    assert "all 3 sessions are up to date" in tick().skip_message


def test_sensor_does_not_rerun_a_recording_already_ingested(layout, write_session, dagster_instance):
    """A root processed with the CLI, then opened in the UI (empty sensor cursor): no re-run, unless the
    file differs from the one the recording asset ingested."""
    import pandas as pd

    from kneenav_pipeline.lib.discovery import recording_signature

    write_session("s01")
    write_session("s02")
    for key in ("s01", "s02"):
        size, mtime = recording_signature(layout.raw_dir / f"{key}.bag")
        layout.table_path("recording", key).parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame({"stream": ["color"], "source_size_bytes": [size],
                      "source_mtime_ns": [mtime + (0 if key == "s01" else 1)]}).to_parquet(
            layout.table_path("recording", key))
    first = _tick(dagster_instance, layout, None)
    second = _tick(dagster_instance, layout, first.cursor)
    assert [r.partition_key for r in second.run_requests] == ["s02"]     # s02's file is not the ingested one
