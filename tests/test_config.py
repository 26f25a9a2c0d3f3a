import pytest
import yaml

from kneenav_pipeline.config import PACKAGE_CONFIG_DIR, load_stage_params, validate_config_dir
from kneenav_pipeline.lib.errors import InputError


def test_shipped_config_and_presets_validate():
    checked = validate_config_dir()
    assert "ingest:ci" in checked and "simulate:demo" in checked


def test_preset_overrides_stage_defaults():
    full = load_stage_params("simulate")
    ci = load_stage_params("simulate", "ci")
    assert full.sensor.color_width == 1920 and full.sensor.depth_width == 848
    assert ci.preset == "ci" and ci.sensor.color_width < full.sensor.color_width
    assert ci.scene.marker_size_mm == full.scene.marker_size_mm  # untouched keys keep the default


def _copy_config(tmp_path):
    for p in PACKAGE_CONFIG_DIR.glob("*.yaml"):
        (tmp_path / p.name).write_text(p.read_text())
    return tmp_path


def test_unknown_key_is_a_clear_error(tmp_path):
    d = _copy_config(tmp_path)
    data = yaml.safe_load((d / "ingest.yaml").read_text())
    data["frames"]["fsp"] = 10
    (d / "ingest.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match=r"ingest\.yaml.*ingest\.frames\.fsp: unknown key"):
        load_stage_params("ingest", config_dir=d)


def test_wrong_type_is_a_clear_error(tmp_path):
    d = _copy_config(tmp_path)
    data = yaml.safe_load((d / "registration.yaml").read_text())
    data["voxel_mm"] = "two"
    (d / "registration.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match=r"registration\.voxel_mm: Input should be a valid number"):
        validate_config_dir(d)


def test_bad_preset_section_is_caught(tmp_path):
    d = _copy_config(tmp_path)
    (d / "ci.yaml").write_text("ingest:\n  frames: {fps: -3}\n")
    with pytest.raises(InputError, match=r"ci\.yaml.*ingest\.frames\.fps"):
        load_stage_params("ingest", "ci", config_dir=d)
    (d / "ci.yaml").write_text("ingset: {}\n")
    with pytest.raises(InputError, match="unknown stage 'ingset'"):
        load_stage_params("ingest", "ci", config_dir=d)
