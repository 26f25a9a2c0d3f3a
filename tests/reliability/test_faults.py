"""Faults: runs killed (SIGKILL) while writing frames, masks or a model leave the previous outputs
intact and the next run completes; re-materializing gives the same outputs; a session whose
recording changes is re-ingested, never mixed with its old frames."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from kneenav_pipeline.lib.discovery import latest_model_version
from kneenav_pipeline.lib.layout import DataLayout
from tests.conftest import copy_root, kneenav_env

SESSION = "s03"


def _start(root: Path, select: str, session: str | None = SESSION) -> subprocess.Popen:
    where = ["--session", session] if session else []
    return subprocess.Popen([sys.executable, "-m", "kneenav_pipeline", "--data", str(root), "materialize", *where,
                             "--select", select], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=kneenav_env(KNEENAV_PRESET="ci"), start_new_session=True)


def _finish(proc: subprocess.Popen) -> None:
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-2000:]


def _kill_when(proc: subprocess.Popen, condition, timeout_s: float = 120.0) -> bool:
    """SIGKILL the run's process group as soon as ``condition()`` holds; False if it ended first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if condition():
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return True
        time.sleep(0.01)
    proc.communicate()
    return False


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _listed(layout: DataLayout, asset: str, columns: list[str]) -> dict[tuple, str]:
    """{(frame_index, column, path within the generation): sha256} of every file the asset's table
    lists (all must exist)."""
    table = pd.read_parquet(layout.table_path(asset, SESSION))
    base = layout.asset_dir(asset, SESSION)
    out = {}
    for r in table.itertuples(index=False):
        for c in columns:
            rel = getattr(r, c)
            if rel:
                assert (base / rel).is_file(), f"{asset} lists {rel}, which is missing"
                out[(int(r.frame_index), c, rel.split("/", 1)[-1])] = _sha(base / rel)
    return out


def _new_generation(layout: DataLayout, asset: str, before: set[str]):
    base = layout.asset_dir(asset, SESSION)
    return lambda: any(p.name not in before and p.name.startswith("g") and any(f.is_file() for f in p.rglob("*"))
                       for p in base.iterdir())


def test_killed_while_writing_frames_or_masks_the_previous_outputs_survive(ci_cohort_materialized, tmp_path):
    root = copy_root(ci_cohort_materialized, tmp_path / "data")
    layout = DataLayout(root)
    rng = np.random.default_rng(5)
    for asset, columns in (("frames", ["color_path", "depth_path"]), ("inpainted_frames", ["path"]),
                           ("bone_masks", ["mask_path"]), ("bone_point_clouds", ["path"])):
        good = _listed(layout, asset, columns)
        before = {p.name for p in layout.asset_dir(asset, SESSION).iterdir()}
        # killed while the new generation is being written, then at a random moment of the run
        assert _kill_when(_start(root, asset), _new_generation(layout, asset, before)), f"{asset} ended unkilled"
        assert _listed(layout, asset, columns) == good
        t_kill = time.monotonic() + float(rng.uniform(2.0, 8.0))
        _kill_when(_start(root, asset), lambda: time.monotonic() >= t_kill)
        assert _listed(layout, asset, columns) == good          # whether it was killed or finished
        # the next run completes, and re-materializing gives the same files (deterministic stages)
        _finish(_start(root, asset))
        assert _listed(layout, asset, columns) == good
        left = [p.name for p in layout.asset_dir(asset, SESSION).iterdir() if p.name.startswith(("g", ".g"))]
        assert len(left) <= 2, f"generations of killed runs were not cleaned up: {left}"


def test_killed_while_training_the_newest_model_stays_loadable(ci_cohort_materialized, tmp_path):
    from kneenav_pipeline.lib.segmentation.train import load_checkpoint

    root = copy_root(ci_cohort_materialized, tmp_path / "data")
    layout = DataLayout(root)
    version = latest_model_version(layout, "segmentation")
    models = layout.model_dir("segmentation")
    before = {p.name for p in models.iterdir()}
    writing = lambda: any(p.name not in before for p in models.iterdir())  # noqa: E731 (the checkpoint's temp folder)
    killed = _kill_when(_start(root, "segmentation_model", session=None), writing)
    assert killed and latest_model_version(layout, "segmentation") == version
    load_checkpoint(layout.model_dir("segmentation", version), "cpu")
    _finish(_start(root, "segmentation_model", session=None))
    newest = latest_model_version(layout, "segmentation")
    assert newest != version and not [p for p in models.iterdir() if p.name.startswith(".")]
    load_checkpoint(layout.model_dir("segmentation", newest), "cpu")


def test_a_changed_recording_is_reingested_not_mixed(ci_cohort_materialized, tmp_path):
    root = copy_root(ci_cohort_materialized, tmp_path / "data")
    layout = DataLayout(root)
    other = _listed(layout, "frames", ["color_path"])
    # s03's recording is replaced by another session's (a re-recorded session)
    rec = root / "raw" / f"{SESSION}.bag"
    rec.write_bytes((root / "raw" / "s01.bag").read_bytes())
    _finish(_start(root, "recording,frames"))
    frames = pd.read_parquet(layout.table_path("frames", SESSION))
    s01 = pd.read_parquet(layout.table_path("frames", "s01"))
    assert len(frames) == len(s01)
    new = _listed(layout, "frames", ["color_path"])
    s01_dir = layout.asset_dir("frames", "s01")
    assert new == {(int(r.frame_index), "color_path", r.color_path.split("/", 1)[-1]): _sha(s01_dir / r.color_path)
                   for r in s01.itertuples(index=False)}
    assert new != other
    assert frames["color_path"].str.split("/").str[0].nunique() == 1       # one generation, the new one
    recording = pd.read_parquet(layout.table_path("recording", SESSION))
    assert int(recording["source_size_bytes"].iloc[0]) == rec.stat().st_size
