"""Parquet IO manager: ``out/tables/<asset>/<session>.parquet``, written atomically.

The root is a local folder or an fsspec URL (``s3://bucket/kneenav``, ``memory://…``): on a local
disk the file is written beside its final name and renamed; on object storage one PUT of the
whole file is already atomic (readers see the old object or the new one, never a part).

Unpartitioned assets are stored as ``out/tables/<asset>/all.parquet``. Outputs are pandas
DataFrames; ``None`` outputs (assets that only write files) are not persisted.
"""

from __future__ import annotations

from dagster import ConfigurableIOManagerFactory, InputContext, OutputContext, UPathIOManager

from ..lib.atomic import write_parquet_atomic
from ..lib.layout import DataLayout


class _ParquetUPathIOManager(UPathIOManager):
    extension = ".parquet"

    def get_asset_relative_path(self, context: InputContext | OutputContext):
        from upath import UPath

        if context.has_asset_partitions:
            return UPath(*context.asset_key.path)
        return UPath(*context.asset_key.path, "all")

    def dump_to_path(self, context: OutputContext, obj, path) -> None:
        import pandas as pd

        if obj is None:
            return
        context.add_output_metadata(step_peak_rss_mb())
        if not isinstance(obj, pd.DataFrame):
            raise TypeError(f"asset {context.asset_key.to_user_string()} must return a pandas DataFrame, "
                            f"got {type(obj).__name__}")
        if _is_local(path):
            write_parquet_atomic(obj, str(path))
            return
        import io

        buf = io.BytesIO()
        obj.to_parquet(buf, index=False)       # serialised first: a failure leaves the old object
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(buf.getvalue())

    def load_from_path(self, context: InputContext, path):
        import pandas as pd

        if _is_local(path):
            return pd.read_parquet(str(path))
        with path.open("rb") as f:
            return pd.read_parquet(f)


def step_peak_rss_mb() -> dict:
    """Peak resident memory (MB) of this process and of its largest waited-for child (FFmpeg).

    Under the multiprocess executor (and one pod per step on Kubernetes) each step is its own
    process, so this is the step's peak; under the in-process executor it is the run's so far.
    """
    import resource

    return {"process_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "children_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1)}


def _is_local(path) -> bool:
    return getattr(path, "protocol", "") in ("", "file", "local")


class ParquetIOManager(ConfigurableIOManagerFactory):
    """Writes each asset's table under ``<root>/out/tables``."""

    root: str

    def create_io_manager(self, context) -> _ParquetUPathIOManager:
        from upath import UPath

        base = UPath(self.root)
        if _is_local(base):
            tables = DataLayout(self.root).tables_dir
            tables.mkdir(parents=True, exist_ok=True)
            return _ParquetUPathIOManager(base_path=UPath(str(tables)))
        return _ParquetUPathIOManager(base_path=base / "out" / "tables")
