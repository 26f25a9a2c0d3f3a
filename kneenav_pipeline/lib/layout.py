"""The data root's layout (DESIGN.md "Data layout"): every path the pipeline reads or writes."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

DEFAULT_DATA_ROOT = "data"
RECORDING_SUFFIXES = (".bag", ".db3")
SESSION_KEY_RE = re.compile(r"^[A-Za-z0-9_-]+$")


def resolve_data_root(cli_value: str | os.PathLike | None = None) -> Path:
    """The data root: ``--data`` if given, else ``$KNEENAV_DATA``, else ``./data``."""
    value = cli_value or os.environ.get("KNEENAV_DATA") or DEFAULT_DATA_ROOT
    return Path(value).expanduser().absolute()


def check_session_key(key: str) -> str:
    """Return ``key`` if it is a valid partition key (``[A-Za-z0-9_-]+``), else raise ValueError."""
    if not SESSION_KEY_RE.match(key or ""):
        raise ValueError(f"session key {key!r} is invalid: use only letters, digits, '_' and '-'")
    return key


@dataclass(frozen=True)
class DataLayout:
    """Paths under one data root. Pure path arithmetic; creates folders only in ``ensure``."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root).absolute())

    # inputs
    @property
    def raw_dir(self) -> Path:
        return self.root / "raw"

    @property
    def sessions_dir(self) -> Path:
        return self.root / "sessions"

    @property
    def preop_dir(self) -> Path:
        return self.root / "preop"

    def manifest_path(self, session: str) -> Path:
        return self.sessions_dir / f"{session}.yaml"

    def manual_labels_dir(self, session: str) -> Path:
        return self.root / "labels" / "manual" / session

    # outputs
    @property
    def out_dir(self) -> Path:
        return self.root / "out"

    @property
    def tables_dir(self) -> Path:
        return self.out_dir / "tables"

    def table_path(self, asset: str, session: str | None = None) -> Path:
        """``out/tables/<asset>/<session>.parquet``; unpartitioned assets use ``all.parquet``."""
        return self.tables_dir / asset / f"{session or 'all'}.parquet"

    def asset_dir(self, asset: str, session: str | None = None) -> Path:
        """``out/<asset>/<session>/``: where an asset writes its files."""
        return self.out_dir / asset / (session or "all")

    def model_dir(self, name: str, version: str | None = None) -> Path:
        base = self.root / "models" / name
        return base / version if version else base

    def sim_ground_truth_dir(self, session: str) -> Path:
        return self.root / "sim" / session / "ground_truth"

    @property
    def dagster_home(self) -> Path:
        return self.root / ".dagster"

    def recordings(self) -> list[Path]:
        """Recordings in ``raw/`` (``*.bag``, ``*.db3``), sorted by name."""
        if not self.raw_dir.is_dir():
            return []
        return sorted(p for p in self.raw_dir.iterdir() if p.is_file() and p.suffix in RECORDING_SUFFIXES)

    def session_keys(self) -> list[str]:
        """Session keys that have a manifest, sorted."""
        if not self.sessions_dir.is_dir():
            return []
        return sorted(p.stem for p in self.sessions_dir.glob("*.yaml"))

    def ensure(self) -> "DataLayout":
        for d in (self.raw_dir, self.sessions_dir, self.preop_dir, self.tables_dir, self.dagster_home):
            d.mkdir(parents=True, exist_ok=True)
        return self
