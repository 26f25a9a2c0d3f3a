"""Parquet IO manager: ``out/tables/<asset>/<session>.parquet``, written atomically.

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
        if not isinstance(obj, pd.DataFrame):
            raise TypeError(f"asset {context.asset_key.to_user_string()} must return a pandas DataFrame, "
                            f"got {type(obj).__name__}")
        write_parquet_atomic(obj, str(path))

    def load_from_path(self, context: InputContext, path):
        import pandas as pd

        return pd.read_parquet(str(path))


class ParquetIOManager(ConfigurableIOManagerFactory):
    """Writes each asset's table under ``<root>/out/tables``."""

    root: str

    def create_io_manager(self, context) -> _ParquetUPathIOManager:
        from upath import UPath

        tables = DataLayout(self.root).tables_dir
        tables.mkdir(parents=True, exist_ok=True)
        return _ParquetUPathIOManager(base_path=UPath(str(tables)))
