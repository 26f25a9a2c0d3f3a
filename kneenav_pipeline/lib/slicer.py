"""3D Slicer's own files: models and clouds (legacy VTK), transforms (ITK), landmarks (Markups).

Coordinates. Our geometry (mm) lives in two frames: a pre-operative mesh's model frame and the
color camera's frame (x right, y down, z forward). Both are read as Slicer's world (RAS): loading a
folder of these files into Slicer shows our numbers. Files hold LPS, as Slicer 4.11+ and ITK
expect: x and y negated (:data:`LPS_FROM_RAS`), and say so (``SPACE=LPS`` in a model file's header,
``"coordinateSystem": "LPS"`` in markups, LPS by ITK's convention in transform files).

Transforms. ITK stores the resampling direction: a transform file holds the map from the fixed
(parent) space to the moving (child) space. For a model (child, model frame) shown in the camera
frame (parent), Slicer's "to parent" transform is ``T_cam_model``; the file holds its inverse,
``T_model_cam``, in LPS: ``LPS_FROM_RAS @ inv(T_cam_model) @ LPS_FROM_RAS``. Slicer applies the
inverse of what it reads to the nodes under the transform, so a model under it lands in the camera
frame. :func:`read_transform` undoes both and returns ``T_cam_model``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import atomic_path, write_text_atomic
from .errors import InputError

LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
                  "Schema/markups-schema-v1.0.0.json#")


def to_lps(points_mm: np.ndarray) -> np.ndarray:
    """(N,3) points (mm) with x and y negated: our (RAS-read) coordinates as an LPS file holds them."""
    return np.asarray(points_mm, float).reshape(-1, 3) * np.array([-1.0, -1.0, 1.0])


def _vtk_header(kind: str) -> str:
    return f"# vtk DataFile Version 4.2\nkneenav {kind}, units mm, SPACE=LPS\nBINARY\nDATASET POLYDATA\n"


def write_vtk_polydata(path: str | Path, points_mm: np.ndarray, *, triangles: np.ndarray | None = None,
                       scalars: dict[str, np.ndarray] | None = None, kind: str = "model") -> Path:
    """Binary legacy VTK polydata (what Slicer's model reader, ``vtkPolyDataReader``, reads), written
    atomically. ``points_mm`` (N,3) in our frame, written in LPS; ``triangles`` (M,3) vertex indices
    as polygons, else every point a vertex cell (a cloud Slicer can show); ``scalars``
    {name: (N,) float} as point data (the first is the active one, for colouring)."""
    pts = to_lps(points_mm)
    if len(pts) == 0:
        raise InputError(f"{path}: no points to write")
    n = len(pts)
    body = [_vtk_header(kind).encode("ascii"), f"POINTS {n} float\n".encode("ascii"),
            pts.astype(">f4").tobytes(), b"\n"]
    # cells in the classic (version 4.2) layout, each row its count then its point ids: every VTK
    # reader reads it, Slicer 4.11's (VTK 8) among them
    if triangles is not None:
        tri = np.asarray(triangles, np.int64).reshape(-1, 3)
        if tri.size and (tri.min() < 0 or tri.max() >= n):
            raise InputError(f"{path}: triangle indices outside the {n} points")
        rows = np.column_stack([np.full(len(tri), 3), tri])
        body += [f"POLYGONS {len(tri)} {rows.size}\n".encode("ascii"), rows.astype(">i4").tobytes(), b"\n"]
    else:
        rows = np.column_stack([np.ones(n, np.int64), np.arange(n)])
        body += [f"VERTICES {n} {rows.size}\n".encode("ascii"), rows.astype(">i4").tobytes(), b"\n"]
    if scalars:
        body.append(f"POINT_DATA {n}\n".encode("ascii"))
        for name, values in scalars.items():
            v = np.asarray(values, float).reshape(-1)
            if len(v) != n:
                raise InputError(f"{path}: scalar {name!r} has {len(v)} values for {n} points")
            body += [f"SCALARS {name} float 1\nLOOKUP_TABLE default\n".encode("ascii"), v.astype(">f4").tobytes(),
                     b"\n"]
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(b"".join(body))
    return Path(path)


def write_transform(path: str | Path, T_cam_model: np.ndarray) -> Path:
    """An ITK transform file (``.tfm`` text or ``.h5``, by suffix, written by SimpleITK, atomically)
    that Slicer loads as the transform taking a model into the camera frame (module docstring)."""
    import SimpleITK as sitk

    T = np.asarray(T_cam_model, float)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(f"{path}: a 4x4 rigid transform is needed, got shape {T.shape}")
    M = LPS_FROM_RAS @ np.linalg.inv(T) @ LPS_FROM_RAS          # resampling direction, LPS
    affine = sitk.AffineTransform(3)
    affine.SetMatrix(M[:3, :3].ravel().tolist())
    affine.SetTranslation(M[:3, 3].tolist())
    path = Path(path)
    with atomic_path(path) as tmp:
        # SimpleITK picks the format by suffix: give the temporary name the real one
        tmp_named = Path(str(tmp) + path.suffix)
        sitk.WriteTransform(affine, str(tmp_named))
        tmp_named.replace(tmp)
    return path


def read_transform(path: str | Path) -> np.ndarray:
    """``T_cam_model`` (4x4) back from a file of :func:`write_transform` (or any ITK affine file)."""
    import SimpleITK as sitk

    tx = sitk.ReadTransform(str(path))
    if tx.GetDimension() != 3:
        raise InputError(f"{path}: a 3-D transform is needed, got {tx.GetDimension()}-D")
    params, centre = np.asarray(tx.GetParameters(), float), np.asarray(tx.GetFixedParameters(), float)
    if len(params) != 12:
        raise InputError(f"{path}: not an affine transform ({tx.GetName()})")
    M = np.eye(4)
    M[:3, :3] = params[:9].reshape(3, 3)
    c = centre[:3] if len(centre) >= 3 else np.zeros(3)
    M[:3, 3] = params[9:12] + c - M[:3, :3] @ c               # ITK: x' = A (x - c) + c + t
    return np.linalg.inv(LPS_FROM_RAS @ M @ LPS_FROM_RAS)


def control_point(label: str, position_mm: np.ndarray, index: int, description: str = "") -> dict:
    """A Markups control point at ``position_mm`` (our frame), stored in LPS."""
    return {"id": str(index), "label": label, "description": description,
            "position": [float(v) for v in to_lps(position_mm)[0]],
            "orientation": [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": True, "visibility": True, "positionStatus": "defined"}


def markup(kind: str, name: str, points: list[tuple[str, np.ndarray, str]], color: tuple[float, float, float]) -> dict:
    """One Markups node: ``kind`` "Fiducial" (points) or "Line" (two points); ``points`` (label,
    (3,) mm, description) in our frame."""
    if kind not in ("Fiducial", "Line"):
        raise ValueError(f"markup kind {kind!r}: Fiducial or Line")
    if kind == "Line" and len(points) != 2:
        raise ValueError(f"a Line markup has two points, got {len(points)}")
    return {"type": kind, "name": name, "coordinateSystem": "LPS", "coordinateUnits": "mm", "locked": True,
            "labelFormat": "%N-%d",
            "controlPoints": [control_point(label, p, k + 1, d) for k, (label, p, d) in enumerate(points)],
            "display": {"visibility": True, "opacity": 1.0, "color": list(color), "selectedColor": list(color),
                        "pointLabelsVisibility": True, "glyphType": "Sphere3D", "glyphScale": 2.0}}


def write_markups(path: str | Path, markups: list[dict]) -> Path:
    """A ``.mrk.json`` file holding ``markups`` (Slicer loads each as a node), written atomically."""
    if not markups:
        raise InputError(f"{path}: no markups to write")
    return write_text_atomic(path, json.dumps({"@schema": MARKUPS_SCHEMA, "markups": markups}, indent=2))


def write_fcsv(path: str | Path, points: list[tuple[str, np.ndarray, str]]) -> Path:
    """Slicer's legacy fiducial list (``.fcsv``, version 4.11 columns) of (label, (3,) mm, description)
    in our frame, stored in LPS: the form that ``slicerio`` and older Slicer releases read."""
    lines = ["# Markups fiducial file version = 4.11", "# CoordinateSystem = LPS",
             "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID"]
    for k, (label, p, desc) in enumerate(points):
        x, y, z = to_lps(p)[0]
        if "," in label or "," in desc:
            raise InputError(f"{path}: a label or description with a comma cannot go in a .fcsv")
        lines.append(f"{k + 1},{x:.6f},{y:.6f},{z:.6f},0,0,0,1,1,1,1,{label},{desc},")
    return write_text_atomic(path, "\n".join(lines) + "\n")
