import pytest
import yaml

from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.lib.manifest import load_manifest, write_manifest
from tests.conftest import manifest_dict


def _write(tmp_path, name, data):
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_valid_manifest_round_trips(tmp_path):
    m = load_manifest(_write(tmp_path, "s01", manifest_dict("s01")))
    assert m.role == "train" and m.markers.femur == [1] and m.preop.femur.units == "mm"
    out = write_manifest(tmp_path / "copy" / "s01.yaml", m)
    assert load_manifest(out) == m


@pytest.mark.parametrize("change, field, message", [
    ({"role": "training"}, "role", "Input should be 'train', 'validation' or 'test'"),
    ({"knee_side": "up"}, "knee_side", "Input should be 'left' or 'right'"),
    ({"colour": "red"}, "colour", "unknown field"),
    ({"preop": {"femur": {"path": "f.ply", "units": "cm"}, "tibia": {"path": "t.ply"}}},
     "preop.femur.units", "Input should be 'mm' or 'm'"),
    ({"markers": {"femur": [1], "tibia": [1]}}, "markers", "assigned to both femur and tibia"),
])
def test_bad_field_names_file_and_field(tmp_path, change, field, message):
    p = _write(tmp_path, "s01", manifest_dict("s01", **change))
    with pytest.raises(InputError) as e:
        load_manifest(p)
    text = str(e.value)
    assert "\n" not in text
    assert str(p) in text and f"field '{field}'" in text and message in text


def test_missing_field(tmp_path):
    data = manifest_dict("s01")
    del data["subject"]
    with pytest.raises(InputError, match=r"field 'subject': required field is missing"):
        load_manifest(_write(tmp_path, "s01", data))


def test_not_yaml_and_session_mismatch(tmp_path):
    p = tmp_path / "s02.yaml"
    p.write_text("session: [unclosed\n")
    with pytest.raises(InputError, match="is not valid YAML"):
        load_manifest(p)
    with pytest.raises(InputError, match="differs from the file name"):
        load_manifest(_write(tmp_path, "s03", manifest_dict("s04")))
