import subprocess
import sys
from pathlib import Path

from dagster import AssetKey, DagsterInstance, DynamicPartitionsDefinition

from kneenav_pipeline.definitions import ALL_ASSETS, build_definitions, defs

DESIGN_ASSET_KEYS = [
    "recording", "frames", "marker_poses", "inpainted_frames", "propagated_labels", "segmentation_search",
    "segmentation_model", "bone_masks", "bone_point_clouds", "bone_registrations",
    "registration_evaluation", "landmark_labels", "landmark_model", "landmark_predictions", "session_report",
]
PROJECT = Path(__file__).resolve().parents[2]


def test_definitions_load_and_hold_every_design_asset():
    """Loaded as `dagster dev` loads them, in a fresh interpreter: in this process Dagster's
    process-wide defs-state storage can point at an instance another test left to the garbage
    collector (tests/conftest.py explains; the full CI run of 2026-12-15 hit it here every time)."""
    import json

    code = ("import json; from dagster import DagsterInstance, Definitions; "
            "from kneenav_pipeline.definitions import defs\n"
            "with DagsterInstance.ephemeral():\n"
            "    Definitions.validate_loadable(defs)\n"
            "    keys = [k.to_user_string() for k in defs.resolve_asset_graph().get_all_asset_keys()]\n"
            "print(json.dumps(sorted(keys)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=PROJECT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    keys = set(json.loads(out.stdout.strip().splitlines()[-1]))
    assert set(DESIGN_ASSET_KEYS) <= keys


def test_groups_and_partitions():
    groups = {k.to_user_string(): a.group_names_by_key[k] for a in ALL_ASSETS for k in a.keys}
    assert groups["frames"] == "ingest" and groups["bone_masks"] == "segmentation"
    assert groups["bone_registrations"] == "registration" and groups["landmark_model"] == "landmarks"
    assert groups["session_report"] == "report"
    parts = {k.to_user_string(): a.partitions_def for a in ALL_ASSETS for k in a.keys}
    assert isinstance(parts["frames"], DynamicPartitionsDefinition) and parts["frames"].name == "sessions"
    assert parts["segmentation_model"] is None and parts["landmark_model"] is None
    names = {s.name for s in defs.sensors} | {s.name for s in defs.schedules}
    assert {"new_recordings", "reprocess_sessions"} <= names


def test_lineage_follows_the_design():
    with DagsterInstance.ephemeral():
        graph = defs.resolve_asset_graph()
    parents = lambda k: {p.to_user_string() for p in graph.get(AssetKey(k)).parent_keys}  # noqa: E731
    assert parents("frames") == {"recording"}
    assert "bone_masks" in parents("bone_point_clouds") and "segmentation_model" in parents("bone_masks")


def test_dagster_cli_validates_workspace():
    proc = subprocess.run([str(Path(sys.executable).with_name("dagster")), "definitions", "validate",
                           "-w", "workspace.yaml"], cwd=PROJECT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Validation successful for code location kneenav_pipeline" in proc.stdout + proc.stderr


def test_data_root_from_env(monkeypatch, tmp_path):
    monkeypatch.setenv("KNEENAV_DATA", str(tmp_path / "elsewhere"))
    d = build_definitions(in_process=True)
    assert d.resources["data_layout"].root == str(tmp_path / "elsewhere")
