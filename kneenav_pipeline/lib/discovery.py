"""Finding new recordings in ``raw/``: the pure logic behind the ``new_recordings`` sensor.

A recording is ready when it has a manifest and its size and mtime are unchanged since the previous
scan (a file still being copied or recorded changes between scans). A ready recording fires once;
if its size or mtime changes later, it fires again (the session is re-ingested). A recording that
the ``recording`` asset already ingested with the same size and mtime (a root processed with the
CLI, then opened in the UI) is marked as fired without a run.

``stale_sessions`` is the logic behind the ``reprocess_sessions`` schedule: the sessions whose
inference ran with an older model version than the newest one on disk.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from .layout import SESSION_KEY_RE, DataLayout


@dataclass
class ScanState:
    """What the previous scan saw: ``seen[name] = [size, mtime_ns]`` and what already fired."""

    seen: dict[str, list[int]] = field(default_factory=dict)
    fired: dict[str, list[int]] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps({"seen": self.seen, "fired": self.fired}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str | None) -> "ScanState":
        if not text:
            return cls()
        try:
            data = json.loads(text)
            return cls(seen=dict(data.get("seen", {})), fired=dict(data.get("fired", {})))
        except (ValueError, AttributeError):
            return cls()


@dataclass
class ScanResult:
    ready: list[tuple[str, Path]]        # (session key, recording) to add and run
    waiting: list[tuple[Path, str]]      # (recording, reason) not ready yet, no action
    skipped: list[tuple[Path, str]]      # (recording, reason) that cannot run until fixed
    state: ScanState


def recording_signature(path: Path) -> list[int]:
    """``[size_bytes, mtime_ns]`` of a recording file: what tells a changed recording apart."""
    st = path.stat()
    return [int(st.st_size), int(st.st_mtime_ns)]


def ingested_signature(layout: DataLayout, session: str) -> list[int] | None:
    """The signature the ``recording`` asset recorded for the session's file, or None."""
    path = layout.table_path("recording", session)
    if not path.is_file():
        return None
    import pandas as pd

    try:
        table = pd.read_parquet(path, columns=["source_size_bytes", "source_mtime_ns"])
    except (ValueError, KeyError, OSError):   # an older table without the columns, or unreadable
        return None
    if table.empty:
        return None
    return [int(table["source_size_bytes"].iloc[0]), int(table["source_mtime_ns"].iloc[0])]


def scan_recordings(layout: DataLayout, previous: ScanState) -> ScanResult:
    """Compare ``raw/`` against the previous scan; see the module docstring for the rules."""
    ready, waiting, skipped = [], [], []
    state = ScanState(seen={}, fired=dict(previous.fired))
    for path in layout.recordings():
        sig = recording_signature(path)
        state.seen[path.name] = sig
        key = path.stem
        if not SESSION_KEY_RE.match(key):
            skipped.append((path, f"file name {path.stem!r} is not a valid session key ([A-Za-z0-9_-])"))
            continue
        if not layout.manifest_path(key).is_file():
            skipped.append((path, f"no manifest {layout.manifest_path(key)}"))
            continue
        if previous.seen.get(path.name) != sig:
            waiting.append((path, "size or mtime changed since the last scan (still being written?)"))
            continue
        if state.fired.get(key) == sig:
            continue
        if key not in state.fired and ingested_signature(layout, key) == sig:
            state.fired[key] = sig          # already ingested from this very file
            continue
        ready.append((key, path))
        state.fired[key] = sig
    return ScanResult(ready=ready, waiting=waiting, skipped=skipped, state=state)


def latest_model_version(layout: DataLayout, name: str) -> str | None:
    """Newest version folder under ``models/<name>/`` (versions sort by name), or None."""
    base = layout.model_dir(name)
    if not base.is_dir():
        return None
    versions = sorted(p.name for p in base.iterdir() if p.is_dir() and not p.name.startswith("."))
    return versions[-1] if versions else None


def stale_sessions(layout: DataLayout, sessions: list[str], segmentation: str | None,
                   landmarks: str | None) -> dict[str, str]:
    """{session: why} for the sessions to reprocess with the newest model versions.

    A session is stale when its ``bone_masks`` (``landmark_predictions``) table was made with
    another segmentation (landmark) model version than ``segmentation`` (``landmarks``). A session
    without that table was never processed: running it first is the sensor's job (``session_job``),
    not reprocessing. A version of None means no such model yet: nothing to redo.
    """
    import pandas as pd

    def used(asset: str, session: str) -> str | None:
        path = layout.table_path(asset, session)
        if not path.is_file():
            return None
        try:
            versions = pd.read_parquet(path, columns=["model_version"])["model_version"].dropna().unique()
        except (ValueError, KeyError, OSError):
            return "unreadable"             # stale: a rerun rewrites it
        return str(versions[0]) if len(versions) == 1 else "mixed"

    stale = {}
    for key in sessions:
        why = []
        for asset, newest, what in (("bone_masks", segmentation, "segmentation"),
                                    ("landmark_predictions", landmarks, "landmark")):
            if newest is None:
                continue
            have = used(asset, key)
            if have is not None and have != newest:
                why.append(f"{what} model {have} -> {newest}")
        if why:
            stale[key] = "; ".join(why)
    return stale
