"""Placeholder assets for capabilities whose issue has not landed yet.

They sit in the graph with their real key, group and dependencies so the lineage is complete, and
raise a clear error when materialized. They never produce outputs.
"""


from dagster import AssetExecutionContext, AssetsDefinition, asset

from ..lib.errors import NotImplementedYet
from .partitions import sessions_partitions


def placeholder_asset(name: str, *, group: str, deps: list[str], issue: int, what: str,
                      partitioned: bool = True) -> AssetsDefinition:
    """An asset ``name`` that raises NotImplementedYet naming ``issue`` when materialized."""
    description = f"{what}\n\nPlaceholder: not implemented yet, see issue {issue}."

    @asset(name=name, group_name=group, deps=deps, description=description,
           partitions_def=sessions_partitions if partitioned else None,
           tags={"kneenav/status": "placeholder"})
    def _placeholder(context: AssetExecutionContext) -> None:
        raise NotImplementedYet(f"asset '{name}' is not implemented yet: see issue {issue}")

    return _placeholder
