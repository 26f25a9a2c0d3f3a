"""The Dagster instance of a data root: its ``dagster.yaml`` under DAGSTER_HOME (<data>/.dagster)."""

from __future__ import annotations

from pathlib import Path

# The Dagster instance of a data root: sqlite storage under DAGSTER_HOME (runs, sensor cursors,
# partitions) and one run at a time: runs on one workstation share its cores and its GPU, and each
# run already runs its independent steps in parallel. Raise it in <data>/.dagster/dagster.yaml.
INSTANCE_CONFIG = """telemetry:
  enabled: false
concurrency:
  runs:
    max_concurrent_runs: 1
"""


# what earlier releases wrote: upgraded to INSTANCE_CONFIG, since nobody edited it
_OLD_INSTANCE_CONFIG = "telemetry:\n  enabled: false\n"


def ensure_instance_config(dagster_home: Path) -> Path:
    """Write the default ``dagster.yaml`` into ``dagster_home`` unless one exists (a user's is kept)."""
    dagster_home.mkdir(parents=True, exist_ok=True)
    path = dagster_home / "dagster.yaml"
    if not path.exists() or path.read_text() == _OLD_INSTANCE_CONFIG:
        path.write_text(INSTANCE_CONFIG)
    return path
