"""Session manifests (``sessions/<session>.yaml``): schema, loading and one-line errors.

Example::

    session: s01
    subject: sub01
    knee_side: left          # left | right
    sex: F                   # F | M | unknown
    sensor: D435i
    role: train              # train | validation | test
    recording: raw/s01.bag   # relative to the data root, or absolute
    preop:
      femur: {path: preop/sub01/femur.ply, units: mm}   # units: mm | m
      tibia: {path: preop/sub01/tibia.ply, units: mm}
    landmarks: preop/sub01/landmarks.json
    markers:
      dictionary: DICT_4X4_50
      size_mm: 20.0
      femur: [1]
      tibia: [2]
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .atomic import write_text_atomic
from .errors import InputError
from .layout import SESSION_KEY_RE, check_session_key


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PreopModel(_Strict):
    path: str = Field(description="mesh file (PLY/STL/OBJ), relative to the data root or absolute")
    units: Literal["mm", "m"] = "mm"


class PreopModels(_Strict):
    femur: PreopModel
    tibia: PreopModel


class MarkerSpec(_Strict):
    dictionary: str = "DICT_4X4_50"
    size_mm: float = Field(20.0, gt=0, lt=500, description="black square edge length, mm")
    femur: list[int] = Field(min_length=1)
    tibia: list[int] = Field(min_length=1)

    @model_validator(mode="after")
    def _disjoint(self):
        shared = set(self.femur) & set(self.tibia)
        if shared:
            raise ValueError(f"marker ids {sorted(shared)} are assigned to both femur and tibia")
        return self


class SessionManifest(_Strict):
    session: str
    subject: str
    knee_side: Literal["left", "right"]
    sex: Literal["F", "M", "unknown"] = "unknown"
    sensor: str = "D435"
    role: Literal["train", "validation", "test"]
    recording: str
    preop: PreopModels
    landmarks: str | None = None
    markers: MarkerSpec
    simulated: bool = False

    @field_validator("session")
    @classmethod
    def _key(cls, v: str) -> str:
        if not SESSION_KEY_RE.match(v):
            raise ValueError("use only letters, digits, '_' and '-'")
        return v

    def resolve(self, root: Path, rel: str) -> Path:
        """A manifest path made absolute against the data root."""
        p = Path(rel)
        return p if p.is_absolute() else Path(root) / p

    def recording_path(self, root: Path) -> Path:
        return self.resolve(root, self.recording)


def _format_validation_error(path: Path, err: ValidationError) -> str:
    first = err.errors()[0]
    field = ".".join(str(x) for x in first["loc"]) or "(top level)"
    msg = first["msg"]
    if first["type"] == "missing":
        msg = "required field is missing"
    elif first["type"] == "extra_forbidden":
        msg = "unknown field"
    more = f" (and {len(err.errors()) - 1} more problems)" if len(err.errors()) > 1 else ""
    return f"manifest {path}: field '{field}': {msg}{more}"


def load_manifest(path: str | Path) -> SessionManifest:
    """Read and validate one manifest; raises InputError with a one-line message naming file and field."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"manifest {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise InputError(f"manifest {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise InputError(f"manifest {path} must be a mapping of fields, got {type(data).__name__}")
    data.setdefault("session", path.stem)
    try:
        manifest = SessionManifest.model_validate(data)
    except ValidationError as e:
        raise InputError(_format_validation_error(path, e)) from None
    if manifest.session != path.stem:
        raise InputError(f"manifest {path}: field 'session': {manifest.session!r} differs from the file name")
    return manifest


def write_manifest(path: str | Path, manifest: SessionManifest) -> Path:
    """Write a manifest atomically as YAML."""
    check_session_key(manifest.session)
    text = yaml.safe_dump(manifest.model_dump(mode="json", exclude_none=True), sort_keys=False)
    return write_text_atomic(path, text)


def training_sessions(layout, with_table: str) -> dict[str, str]:
    """{session: subject} of the train-role sessions whose ``with_table`` asset table exists and
    has rows (a session without manual labels has an empty ``propagated_labels`` table)."""
    import pyarrow.parquet as pq

    out = {}
    for s in layout.session_keys():
        m = load_manifest(layout.manifest_path(s))
        path = layout.table_path(with_table, s)
        if m.role == "train" and path.exists() and pq.ParquetFile(path).metadata.num_rows > 0:
            out[s] = m.subject
    return out


def test_sessions(layout, *with_tables: str) -> list[str]:
    """The test-role sessions whose ``with_tables`` asset tables all exist, in key order."""
    keys = [s for s in layout.session_keys() if all(layout.table_path(t, s).is_file() for t in with_tables)]
    return [s for s in keys if load_manifest(layout.manifest_path(s)).role == "test"]
