"""Finding new recordings in ``raw/``: the pure logic behind the ``new_recordings`` sensor.

A recording is ready when it has a manifest and its size and mtime are unchanged since the previous
scan (a file still being copied or recorded changes between scans). A ready recording fires once;
if its size or mtime changes later, it fires again (the session is re-ingested).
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


def scan_recordings(layout: DataLayout, previous: ScanState) -> ScanResult:
    """Compare ``raw/`` against the previous scan; see the module docstring for the rules."""
    ready, waiting, skipped = [], [], []
    state = ScanState(seen={}, fired=dict(previous.fired))
    for path in layout.recordings():
        st = path.stat()
        sig = [st.st_size, st.st_mtime_ns]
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
