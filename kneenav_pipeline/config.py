"""Typed run parameters, read from ``assets_config/*.yaml`` (one file per stage).

``assets_config/<stage>.yaml`` holds a stage's defaults; ``ci.yaml`` and ``demo.yaml`` are presets
that override some of them, keyed by stage. Every section is a pydantic model (:mod:`.params`) that
forbids unknown keys, so a typo or a wrong type is a one-line error naming the file and the key.
Dagster-free: the CLI, the simulator and the Dagster resources all read parameters through
:func:`load_stage_params`.
"""

from __future__ import annotations

import copy
from functools import lru_cache
from pathlib import Path

import yaml
from pydantic import ValidationError

from .lib.errors import InputError
from .params import STAGES, StageParams

PACKAGE_CONFIG_DIR = Path(__file__).resolve().parent.parent / "assets_config"
PRESETS = ("ci", "demo")


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text()) if path.exists() else {}
    except yaml.YAMLError as e:
        raise InputError(f"config {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"config {path} must be a mapping, got {type(data).__name__}")
    return data


def deep_merge(base: dict, over: dict) -> dict:
    """``base`` with ``over`` merged in, section by section (a copy; neither is changed)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _validate(stage: str, data: dict, source: str) -> StageParams:
    try:
        return STAGES[stage].model_validate(data)
    except ValidationError as e:
        first = e.errors()[0]
        key = ".".join(str(x) for x in first["loc"])
        msg = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
        raise InputError(f"config {source}: {stage}.{key}: {msg}") from None


def load_stage_params(stage: str, preset: str | None = None, config_dir: str | Path | None = None,
                      overrides: dict | None = None) -> StageParams:
    """Parameters of one stage: ``<stage>.yaml``, then the preset's section, then ``overrides``."""
    if stage not in STAGES:
        raise InputError(f"unknown config stage {stage!r}; known: {', '.join(STAGES)}")
    config_dir = Path(config_dir) if config_dir else PACKAGE_CONFIG_DIR
    path = config_dir / f"{stage}.yaml"
    data = _read_yaml(path)
    source = str(path)
    if preset:
        if preset not in PRESETS:
            raise InputError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
        preset_path = config_dir / f"{preset}.yaml"
        preset_data = _read_yaml(preset_path)
        unknown = set(preset_data) - set(STAGES)
        if unknown:
            raise InputError(f"config {preset_path}: unknown stage {sorted(unknown)[0]!r}")
        data = deep_merge(data, preset_data.get(stage) or {})
        source = f"{path} + {preset_path}"
    if overrides:
        data = deep_merge(data, overrides)
        source += " + overrides"
    return _validate(stage, data, source)


def parse_set_overrides(items: list[str]) -> dict:
    """``["sensor.depth_width=640", "scene.occluders=false"]`` -> a nested overrides dict (values
    parsed as YAML); validated later with the stage's parameters like the YAML files."""
    import yaml

    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--set {item!r}: give KEY=VALUE, e.g. sensor.depth_width=640")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise InputError(f"--set {item!r}: the value is not valid YAML") from None
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"--set {item!r}: {part} is set to a value and used as a section")
        node[parts[-1]] = value
    return out


@lru_cache(maxsize=64)
def _cached(stage: str, preset: str | None, config_dir: str) -> StageParams:
    return load_stage_params(stage, preset, config_dir)


def stage_params(stage: str, preset: str | None = None, config_dir: str | Path | None = None) -> StageParams:
    """Cached :func:`load_stage_params` (no overrides); the result must not be mutated."""
    return _cached(stage, preset or None, str(config_dir or PACKAGE_CONFIG_DIR))


def validate_config_dir(config_dir: str | Path | None = None) -> list[str]:
    """Validate every stage file and every preset; returns the (stage, preset) combinations checked."""
    checked = []
    for preset in (None, *PRESETS):
        for stage in STAGES:
            load_stage_params(stage, preset, config_dir)
            checked.append(f"{stage}:{preset or 'default'}")
    return checked
