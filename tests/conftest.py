"""Shared fixtures: a temporary data root, manifests, a persistent Dagster instance."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from kneenav_pipeline.lib.layout import DataLayout

SHARED_DATA = Path(os.environ.get("KNEENAV_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def manifest_dict(session: str, **over) -> dict:
    d = {
        "session": session, "subject": "sub01", "knee_side": "left", "sex": "F", "sensor": "D435",
        "role": "train", "recording": f"raw/{session}.bag",
        "preop": {"femur": {"path": "preop/sub01/femur.ply", "units": "mm"},
                  "tibia": {"path": "preop/sub01/tibia.ply", "units": "mm"}},
        "landmarks": "preop/sub01/landmarks.json",
        "markers": {"dictionary": "DICT_4X4_50", "size_mm": 20.0, "femur": [1], "tibia": [2]},
    }
    d.update(over)
    return d


@pytest.fixture
def layout(tmp_path) -> DataLayout:
    return DataLayout(tmp_path / "data").ensure()


@pytest.fixture
def write_session(layout):
    def _write(session: str, recording_bytes: bytes | None = b"\0" * 64, **over) -> Path:
        path = layout.manifest_path(session)
        path.write_text(yaml.safe_dump(manifest_dict(session, **over)))
        if recording_bytes is not None:
            (layout.raw_dir / f"{session}.bag").write_bytes(recording_bytes)
        return path
    return _write


@pytest.fixture
def dagster_instance(layout, monkeypatch):
    from dagster import DagsterInstance

    monkeypatch.setenv("DAGSTER_HOME", str(layout.dagster_home))
    monkeypatch.setenv("KNEENAV_DATA", str(layout.root))
    # Not entered as a context manager: entering makes its defs-state storage the process-wide
    # current one, and a later test that loads definitions would then find a disposed instance.
    instance = DagsterInstance.get()
    try:
        yield instance
    finally:
        instance.dispose()


EVERY_ASSET = "recording,frames,marker_poses,inpainted_frames,propagated_labels,segmentation_search," \
    "segmentation_model,bone_masks,bone_point_clouds,bone_registrations,registration_evaluation," \
    "landmark_labels,landmark_model,landmark_predictions,session_report,slicer_export"


def kneenav_env(**extra) -> dict:
    """The environment for a ``kneenav`` subprocess: no DAGSTER_HOME/KNEENAV_DATA leaking in."""
    env = {k: v for k, v in os.environ.items() if k not in ("DAGSTER_HOME", "KNEENAV_DATA")}
    env.update(extra)
    return env


@pytest.fixture(scope="session")
def ci_cohort_materialized(tmp_path_factory) -> Path:
    """A 3-subject ci cohort (s01, s02 train; s03 test) with every asset materialized through
    ``kneenav materialize --all`` (ci preset). Read-only for tests: copy it with ``copy_root``."""
    from kneenav_pipeline.sim.cohort import simulate_cohort
    from tests.sim.conftest import tiny_params

    root = tmp_path_factory.mktemp("ci_cohort")
    simulate_cohort(root, tiny_params(subjects=3, seconds=1.0), seed=31)
    proc = subprocess.run([sys.executable, "-m", "kneenav_pipeline", "--data", str(root), "materialize", "--all",
                           "--select", EVERY_ASSET], capture_output=True, text=True,
                          env=kneenav_env(KNEENAV_PRESET="ci"), timeout=900)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    return root


def copy_root(src: Path, dst: Path) -> Path:
    """Copy a data root keeping file times (the sensor tells recordings apart by size and mtime)."""
    shutil.copytree(src, dst, copy_function=shutil.copy2, symlinks=True)
    return dst


@pytest.fixture(autouse=True)
def _live_dagster_defs_state_storage():
    """Dagster 1.13 keeps the defs-state storage of the last instance entered (``with instance``)
    in a context variable, and loading definitions reads it. If a test leaves one behind whose
    instance is then garbage-collected, a later test that loads definitions fails with "Attempted
    to resolve undefined DagsterInstance weakref" (seen in CI, depending on GC timing). Each test
    therefore runs inside a live ephemeral instance."""
    from dagster import DagsterInstance

    with DagsterInstance.ephemeral():
        yield
