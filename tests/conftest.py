"""Shared fixtures: a temporary data root, manifests, a persistent Dagster instance."""

from __future__ import annotations

import os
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
    with DagsterInstance.get() as instance:
        yield instance
