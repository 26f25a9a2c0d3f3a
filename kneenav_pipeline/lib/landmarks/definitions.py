"""Model-frame landmark files: reading, validation, and the surface path of line landmarks.

File format ``kneenav-landmarks/1`` (JSON, one file per subject, named by the session manifest's
``landmarks`` field)::

    {"format": "kneenav-landmarks/1", "units": "mm", "subject": "sub01",
     "femur": {"bone": "femur", "side": "left", "units": "mm", "frame": "model",
               "points": {"knee_centre": [x, y, z], "medial_epicondyle": [x, y, z], ...},
               "lines":  {"whitesides_line": [[x, y, z], [x, y, z]]},
               "raters": {"medial_epicondyle": [{"rater": 1, "xyz": [x, y, z]}, ...]}},   # optional
     "tibia": {... "lines": {"ap_axis": [[...], [...]]}, ...}}

Coordinates are in the frame of the pre-operative mesh of that bone (the manifest's ``preop``
file), in millimetres. A line is given by two points on the bone surface; the landmark is the
surface curve between them (for Whiteside's line: the trochlear groove, from the intercondylar
notch to the anterior end of the groove). ``raters`` holds the individual picks of several
observers where the file has them (the VSD femora: 5 raters x 4 trials); the point itself is their
mean.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError

FORMAT = "kneenav-landmarks/1"
FEMUR = ("knee_centre", "whitesides_line", "medial_epicondyle", "lateral_epicondyle", "anterior_cortex",
         "distal_medial_condyle", "distal_lateral_condyle", "posterior_medial_condyle",
         "posterior_lateral_condyle")
TIBIA = ("knee_centre", "ap_axis", "medial_plateau", "lateral_plateau")
KNOWN = {"femur": FEMUR, "tibia": TIBIA}
KNOWN_LINES = ("whitesides_line", "ap_axis")    # the lines among the known landmarks


@dataclass
class Landmark:
    """One landmark of one bone. ``points_mm``: (1,3) for a point, (2,3) for a line (model frame).
    ``raters``: (n,4) rows ``rater, x, y, z`` (mm) of individual picks, or empty."""

    bone: str
    name: str
    kind: str                                   # "point" | "line"
    points_mm: np.ndarray
    raters: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    @property
    def key(self) -> str:
        return f"{self.bone}/{self.name}"


def _vec(value, shape, where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: not a list of numbers") from None
    if a.shape != shape or not np.isfinite(a).all():
        raise InputError(f"{where}: expected {'x, y, z' if shape == (3,) else 'two [x, y, z] points'} "
                         f"(finite mm), got {np.asarray(value).tolist()!r:.60}")
    return a


def load_landmarks(path: str | Path, mesh_extent_mm: dict[str, float] | None = None) -> list[Landmark]:
    """Landmarks of both bones from a ``kneenav-landmarks/1`` file, in the order of
    :data:`FEMUR` then :data:`TIBIA` (unknown names after them).

    ``mesh_extent_mm``: {bone: bounding-box diagonal of its mesh (mm)}; when given, a landmark
    farther than that diagonal from the origin is refused as a unit or frame mistake. Raises
    :class:`InputError` naming the file and the field.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"landmark file {path} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"landmark file {path} is not JSON: {e}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"landmark file {path}: field 'format' must be {FORMAT!r}")
    if data.get("units") != "mm":
        raise InputError(f"landmark file {path}: field 'units' must be 'mm', got {data.get('units')!r}")
    out = []
    for bone in ("femur", "tibia"):
        block = data.get(bone)
        if block is None:
            continue
        if not isinstance(block, dict) or block.get("frame", "model") != "model" or block.get("units", "mm") != "mm":
            raise InputError(f"landmark file {path}: field '{bone}' must be a block in the model frame, mm")
        raters = block.get("raters") or {}
        entries = [(n, "point", p) for n, p in (block.get("points") or {}).items()]
        entries += [(n, "line", p) for n, p in (block.get("lines") or {}).items()]
        order = {n: i for i, n in enumerate(KNOWN[bone])}
        for name, kind, value in sorted(entries, key=lambda e: (order.get(e[0], len(order)), e[0])):
            where = f"landmark file {path}: field '{bone}.{kind}s.{name}'"
            pts = _vec(value, (3,), where)[None] if kind == "point" else _vec(value, (2, 3), where)
            if kind == "line" and np.linalg.norm(pts[1] - pts[0]) < 1.0:
                raise InputError(f"{where}: the two points are under 1 mm apart")
            if mesh_extent_mm and bone in mesh_extent_mm and np.abs(pts).max() > 2 * mesh_extent_mm[bone]:
                raise InputError(f"{where}: {np.abs(pts).max():.0f} mm from the model origin, beyond the "
                                 f"{bone} mesh ({mesh_extent_mm[bone]:.0f} mm across): wrong units or frame?")
            picks = np.array([[e["rater"], *e["xyz"]] for e in raters.get(name, [])], float).reshape(-1, 4)
            out.append(Landmark(bone, name, kind, pts, picks))
    if not out:
        raise InputError(f"landmark file {path} defines no femur or tibia landmark")
    return out


def surface_path(landmark: Landmark, mesh, step_mm: float = 1.0) -> np.ndarray:
    """(n,3) model-frame points of the landmark on the bone surface, mm: the point itself, or for a
    line its chord sampled every ``step_mm`` and each sample moved to the closest surface point
    (the chord of a groove runs inside the bone; the landmark a surgeon sees is on the surface)."""
    if landmark.kind == "point":
        return landmark.points_mm.copy()
    a, b = landmark.points_mm
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / step_mm)) + 1)
    chord = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    closest = scene.compute_closest_points(o3d.core.Tensor(chord.astype(np.float32)))["points"].numpy()
    closest = closest.astype(float)
    closest[0], closest[-1] = a, b
    return np.asarray(closest, float)
