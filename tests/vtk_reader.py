"""VTK's legacy polydata reader (the one 3D Slicer's model reader wraps), for the tests that read
back what ``kneenav export slicer`` writes.

``vtkDataReader`` sets the process's LC_CTYPE to "C" while it parses and leaves it there, which
turns every later ``Path.read_text()`` of this process into ASCII; the locale is put back here.
"""

from __future__ import annotations

import locale
from pathlib import Path

import numpy as np


def read_polydata(path: Path):
    """(header, vtkPolyData, points (N,3) float, polygons (M,3) or None) of a legacy VTK file."""
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    saved = locale.setlocale(locale.LC_ALL)
    try:
        reader = vtk.vtkPolyDataReader()
        reader.SetFileName(str(path))
        reader.Update()
        assert reader.IsFilePolyData(), f"{path} is not VTK polydata"
        data = reader.GetOutput()
        header = reader.GetHeader()
    finally:
        locale.setlocale(locale.LC_ALL, saved)
    pts = vtk_to_numpy(data.GetPoints().GetData()).astype(float)
    polys = vtk_to_numpy(data.GetPolys().GetData()).reshape(-1, 4)[:, 1:] if data.GetNumberOfPolys() else None
    return header, data, pts, polys
