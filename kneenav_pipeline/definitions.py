"""The Definitions object that workspace.yaml, ``dg`` and the CLI load.

The data root comes from ``$KNEENAV_DATA`` (default ``./data``; the CLI sets it from ``--data``),
the parameter preset from ``$KNEENAV_PRESET`` (``ci``, ``demo`` or empty for the stage defaults),
and where steps run from ``$KNEENAV_DEPLOYMENT``: ``local`` (the multiprocess executor) or ``k8s``
(one Kubernetes pod per step, ``defs/deployment.py``).
"""

from __future__ import annotations

import os

from dagster import Definitions, in_process_executor

from .lib.layout import resolve_data_root
from .defs import automation, export, ingest, landmarks, registration, report, segmentation
from .defs.deployment import cluster_executor, deployment, local_executor
from .defs.io_manager import ParquetIOManager
from .defs.resources import ComputeDeviceResource, DataLayoutResource, FFmpegResource, ParamsResource

STAGE_MODULES = [ingest, segmentation, registration, landmarks, report, export]


def build_resources(data_root: str | None = None, preset: str | None = None) -> dict:
    """The resources for one data root and parameter preset."""
    root = str(resolve_data_root(data_root))
    preset = os.environ.get("KNEENAV_PRESET", "") if preset is None else preset
    return {
        "data_layout": DataLayoutResource(root=root),
        "params": ParamsResource(preset=preset),
        "compute": ComputeDeviceResource(device=os.environ.get("KNEENAV_DEVICE", "auto")),
        "ffmpeg": FFmpegResource(binary=os.environ.get("KNEENAV_FFMPEG", "")),
        "io_manager": ParquetIOManager(root=root),
    }


ALL_ASSETS = [a for m in STAGE_MODULES for a in m.assets]
ALL_ASSET_CHECKS = [c for m in STAGE_MODULES for c in m.asset_checks]


def build_definitions(data_root: str | None = None, preset: str | None = None,
                      in_process: bool = False) -> Definitions:
    """Definitions for one data root; ``in_process`` uses the in-process executor (tests, CLI)."""
    if in_process:
        executor = in_process_executor
    else:
        executor = cluster_executor() if deployment() == "k8s" else local_executor()
    return Definitions(
        assets=ALL_ASSETS,
        asset_checks=ALL_ASSET_CHECKS,
        jobs=automation.jobs,
        sensors=automation.sensors,
        schedules=automation.schedules,
        resources=build_resources(data_root, preset),
        executor=executor,
    )


defs = build_definitions()
