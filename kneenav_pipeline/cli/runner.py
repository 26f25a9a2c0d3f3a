"""Materializing assets from Python (the CLI's `materialize` and `demo`): phases and sessions.

Partitioned (per-session) and unpartitioned (training) assets cannot share one run, so a selection
is cut, in topological order, into phases of one partitioning each; partitioned phases run once per
session, unpartitioned ones once.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ..lib.errors import KneeNavError
from ..defs.instance import ensure_instance_config
from ..lib.layout import DataLayout


@dataclass(frozen=True)
class CheckFailure:
    """An asset check that ran and did not pass."""

    asset: str
    check: str
    session: str | None
    severity: str          # "ERROR" | "WARN"
    message: str

    def line(self) -> str:
        where = f" [{self.session}]" if self.session else ""
        return f"check {self.asset}.{self.check}{where} failed ({self.severity}): {self.message}"


@dataclass
class PhaseRun:
    assets: list[str]
    session: str | None
    success: bool
    error: str | None
    run_id: str
    failed_checks: list[CheckFailure] = field(default_factory=list)


def use_data_root(root: Path) -> DataLayout:
    """Point the environment at a data root (KNEENAV_DATA, DAGSTER_HOME) and make its folders."""
    layout = DataLayout(root).ensure()
    os.environ["KNEENAV_DATA"] = str(layout.root)
    os.environ.setdefault("DAGSTER_HOME", str(layout.dagster_home))
    ensure_instance_config(Path(os.environ["DAGSTER_HOME"]))
    return layout


def toposorted_asset_keys() -> list[str]:
    """Every asset key, upstream first (ties broken by name, so the order is stable)."""
    from graphlib import TopologicalSorter

    from ..definitions import ALL_ASSETS

    graph = {}
    for a in ALL_ASSETS:
        for k in a.keys:
            graph[k.to_user_string()] = {d.to_user_string() for d in a.asset_deps[k]}
    ts = TopologicalSorter(graph)
    ts.prepare()
    order = []
    while ts.is_active():
        ready = sorted(ts.get_ready())
        order += ready
        ts.done(*ready)
    return order


def plan_phases(selected: list[str]) -> list[tuple[bool, list[str]]]:
    """Cut ``selected`` asset keys into [(partitioned, keys)] phases in topological order."""
    from ..definitions import ALL_ASSETS

    known = toposorted_asset_keys()
    unknown = [s for s in selected if s not in known]
    if unknown:
        raise KneeNavError(f"unknown asset {unknown[0]!r}; known assets: {', '.join(known)}")
    partitioned = {k.to_user_string(): a.partitions_def is not None
                   for a in ALL_ASSETS for k in a.keys}
    phases: list[tuple[bool, list[str]]] = []
    for key in known:
        if key not in selected:
            continue
        if phases and phases[-1][0] == partitioned[key]:
            phases[-1][1].append(key)
        else:
            phases.append((partitioned[key], [key]))
    return phases


def _first_error(result) -> str:
    for event in result.all_events:
        if event.is_step_failure and event.step_failure_data and event.step_failure_data.error:
            err = event.step_failure_data.error
            while err.cause is not None and err.cls_name in ("DagsterExecutionStepExecutionError",):
                err = err.cause
            text = err.message.strip().splitlines()[0]
            prefix = text.split(": ", 1)
            if len(prefix) == 2 and prefix[0].endswith(err.cls_name):
                text = prefix[1]  # drop the "module.ClassName: " of the exception
            return f"{event.step_key}: {text}"
    return "run failed (see the Dagster logs)"


def _check_message(evaluation) -> str:
    """The check's own description, else its metadata in one line."""
    if evaluation.description:
        return evaluation.description.strip().splitlines()[0]
    items = []
    for k, v in (evaluation.metadata or {}).items():
        value = getattr(v, "value", v)
        items.append(f"{k}={value}")
    return ", ".join(items)[:300] or "no details"


def failed_checks(result, session: str | None) -> list[CheckFailure]:
    """The asset checks of a run that did not pass, in the order they ran."""
    out = []
    for ev in result.get_asset_check_evaluations():
        if ev.passed:
            continue
        out.append(CheckFailure(ev.asset_key.to_user_string(), ev.check_name, session,
                                getattr(ev.severity, "value", str(ev.severity)), _check_message(ev)))
    return out


def materialize_assets(layout: DataLayout, selected: list[str], sessions: list[str], *,
                       preset: str | None = None, progress=None, log_level: str = "WARNING") -> list[PhaseRun]:
    """Materialize ``selected`` for ``sessions`` in a persistent instance; stops at the first failure."""
    from dagster import AssetSelection, DagsterInstance, materialize

    from ..definitions import ALL_ASSET_CHECKS, ALL_ASSETS, build_resources

    phases = plan_phases(selected)
    instance = DagsterInstance.get()
    if sessions:
        known = set(instance.get_dynamic_partitions("sessions"))
        missing = [s for s in sessions if s not in known]
        if missing:
            instance.add_dynamic_partitions("sessions", missing)
    resources = build_resources(str(layout.root), preset)
    runs: list[PhaseRun] = []
    for partitioned, keys in phases:
        targets = sessions if partitioned else [None]
        if partitioned and not sessions:
            raise KneeNavError(f"assets {', '.join(keys)} are per session: give --session KEY or --all")
        for session in targets:
            if progress:
                progress(keys, session)
            result = materialize(
                [*ALL_ASSETS, *ALL_ASSET_CHECKS], selection=AssetSelection.assets(*keys),
                partition_key=session, instance=instance, resources=resources, raise_on_error=False,
                run_config={"loggers": {"console": {"config": {"log_level": log_level}}}},
                tags={"kneenav/cli": "materialize"})
            run = PhaseRun(keys, session, result.success, None if result.success else _first_error(result),
                           result.run_id, failed_checks(result, session))
            runs.append(run)
            if not run.success:
                return runs
    return runs
