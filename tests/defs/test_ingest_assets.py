"""Ingest assets through dagster.materialize and through the CLI, on bag and db3 sessions."""

import shutil

import pandas as pd
import pytest
from dagster import AssetSelection, materialize

from kneenav_pipeline.cli import main
from kneenav_pipeline.definitions import ALL_ASSET_CHECKS, ALL_ASSETS, build_resources
from tests.sim.conftest import sim_bag, sim_db3_trailer  # noqa: F401


@pytest.mark.parametrize("which", ["sim_bag", "sim_db3_trailer"])
def test_ingest_assets_materialize(which, request, tmp_path, monkeypatch):
    src, row = request.getfixturevalue(which)
    root = tmp_path / "data"
    shutil.copytree(src, root)
    monkeypatch.setenv("DAGSTER_HOME", str(root / ".dagster"))
    from dagster import DagsterInstance

    (root / ".dagster").mkdir(exist_ok=True)
    with DagsterInstance.get() as instance:
        instance.add_dynamic_partitions("sessions", ["s01"])
        result = materialize([*ALL_ASSETS, *ALL_ASSET_CHECKS], selection=AssetSelection.groups("ingest"),
                             partition_key="s01", instance=instance, resources=build_resources(str(root), "ci"))
        assert result.success
        checks = [e for e in result.all_events if e.event_type_value == "ASSET_CHECK_EVALUATION"]
        assert {e.event_specific_data.check_name for e in checks} == {
            "recording_has_required_streams", "recording_is_complete", "frames_count_matches_duration",
            "inpainted_frames_have_no_markers"}
        assert all(e.event_specific_data.passed for e in checks)
    frames = pd.read_parquet(root / "out" / "tables" / "frames" / "s01.parquet")
    assert len(frames) == 5 and (root / "out" / "frames" / "s01" / frames.color_path[0]).exists()
    rec = pd.read_parquet(root / "out" / "tables" / "recording" / "s01.parquet")
    assert set(rec["kind"]) == {"color", "depth"}
    poses = pd.read_parquet(root / "out" / "tables" / "marker_poses" / "s01.parquet")
    # both bones' markers are seen in most frames, each with the manifest's bone
    assert set(poses["bone"]) == {"femur", "tibia"} and poses["accepted"].mean() > 0.9
    assert poses["frame_index"].nunique() >= 2
    inpainted = pd.read_parquet(root / "out" / "tables" / "inpainted_frames" / "s01.parquet")
    assert len(inpainted) == len(frames) and (inpainted["masked_px"] > 0).sum() == poses["frame_index"].nunique()
    assert all((root / "out" / "inpainted_frames" / "s01" / p).exists() for p in inpainted["path"])


def test_cli_materialize_session(sim_bag, tmp_path, capsys):
    import os
    import subprocess
    import sys

    src, _ = sim_bag
    root = tmp_path / "data"
    shutil.copytree(src, root)
    env = {k: v for k, v in os.environ.items() if k not in ("DAGSTER_HOME", "KNEENAV_DATA")}
    proc = subprocess.run([sys.executable, "-m", "kneenav_pipeline", "--data", str(root), "materialize",
                           "--session", "s01", "--select", "recording,frames,marker_poses,inpainted_frames"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "materializing recording,frames,marker_poses,inpainted_frames [s01]" in proc.stdout
    for asset in ("frames", "marker_poses", "inpainted_frames"):
        assert (root / "out" / "tables" / asset / "s01.parquet").exists()
    assert (root / ".dagster" / "dagster.yaml").exists()          # DAGSTER_HOME defaults to <data>/.dagster
    capsys.readouterr()
    assert main(["--data", str(root), "results", "--json", "-"]) == 0
    assert '"frames": 5' in capsys.readouterr().out
