"""Bone meshes in millimetres."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputError


def load_mesh_mm(path: str | Path, units: str | None = None):
    """Load PLY/STL/OBJ as a trimesh in mm. ``units``: "mm", "m" or None (detect: a bone whose
    bounding box diagonal is under 2 is in metres)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh {path} does not exist")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many types on corrupt files
        raise InputError(f"mesh {path} cannot be read as {path.suffix[1:].upper() or 'a mesh'}: "
                         f"{type(e).__name__} {e}") from None
    if mesh.vertices.shape[0] < 4 or mesh.faces.shape[0] < 4:
        raise InputError(f"mesh {path} is empty")
    if not np.isfinite(mesh.vertices).all():
        raise InputError(f"mesh {path} has non-finite (NaN or inf) vertices")
    thickness = np.linalg.svd(mesh.vertices - mesh.vertices.mean(axis=0), compute_uv=False)
    if thickness[2] <= 1e-6 * max(thickness[0], 1e-12) or mesh.area <= 0:
        raise InputError(f"mesh {path} is flat or has no area: not a bone surface")
    diag = float(np.linalg.norm(mesh.extents))
    if units is None:
        units = "m" if diag < 2.0 else "mm"
    if units == "m":
        mesh.apply_scale(1000.0)
    elif units != "mm":
        raise InputError(f"mesh {path}: unknown units {units!r} (mm or m)")
    if not 20.0 < float(np.linalg.norm(mesh.extents)) < 1500.0:
        raise InputError(f"mesh {path}: size {np.linalg.norm(mesh.extents):.3g} mm is not a bone "
                         f"(declared units {units!r} wrong?)")
    return mesh


def load_preop_meshes(manifest, root: str | Path) -> dict:
    """{"femur": trimesh, "tibia": trimesh} of a session manifest's pre-op models, in mm."""
    out = {}
    for bone in ("femur", "tibia"):
        spec = getattr(manifest.preop, bone)
        out[bone] = load_mesh_mm(manifest.resolve(Path(root), spec.path), spec.units)
    return out
