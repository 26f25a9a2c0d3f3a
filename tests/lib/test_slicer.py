"""3D Slicer's file formats as the real readers take them: ITK transforms through SimpleITK (LPS,
resampling direction), legacy VTK polydata through VTK's reader (Slicer's), Markups JSON against
the markups schema's constraints, .fcsv through slicerio."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.lib.slicer import (LPS_FROM_RAS, markup, read_transform, to_lps, write_fcsv, write_markups,
                                         write_transform, write_vtk_polydata)

SCHEMA = Path(__file__).resolve().parents[1] / "data" / "slicer" / "markups-schema-v1.0.0-constraints.json"


def _rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.uniform(-300, 300, 3)
    return T


def _sitk_matrix(tx) -> np.ndarray:
    """The 4x4 map of a SimpleITK affine transform (x' = A (x - c) + c + t)."""
    p, c = np.asarray(tx.GetParameters()), np.asarray(tx.GetFixedParameters())
    M = np.eye(4)
    M[:3, :3] = p[:9].reshape(3, 3)
    M[:3, 3] = p[9:] + c - M[:3, :3] @ c
    return M


@pytest.mark.parametrize("suffix", [".tfm", ".h5"])
def test_transform_files_read_back_with_simpleitk_as_ours(tmp_path, suffix):
    import SimpleITK as sitk

    T_cam_model = _rigid(3)
    path = write_transform(tmp_path / f"femur_T_cam_model{suffix}", T_cam_model)
    tx = sitk.ReadTransform(str(path))
    M = _sitk_matrix(tx)
    # the file: the resampling direction (camera -> model) in LPS; flipped to ours and inverted: T_cam_model
    assert np.abs(np.linalg.inv(LPS_FROM_RAS @ M @ LPS_FROM_RAS) - T_cam_model).max() < 1e-9
    assert np.abs(read_transform(path) - T_cam_model).max() < 1e-9
    # what ITK does with it: a camera point (LPS) goes to where the model has it (LPS)
    p_model = np.array([12.5, -40.0, 7.25])
    p_cam = T_cam_model[:3, :3] @ p_model + T_cam_model[:3, 3]
    moved = np.asarray(tx.TransformPoint(to_lps(p_cam)[0].tolist()))
    assert np.abs(moved - to_lps(p_model)[0]).max() < 1e-9
    assert not list(tmp_path.glob(".*"))                     # no temporary left behind
    with pytest.raises(InputError, match="4x4"):
        write_transform(tmp_path / "bad.tfm", np.eye(3))


def test_vtk_models_and_clouds_load_in_vtks_reader(tmp_path):
    import trimesh
    from vtk.util.numpy_support import vtk_to_numpy

    from tests.vtk_reader import read_polydata

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=25.0)
    write_vtk_polydata(tmp_path / "femur.vtk", mesh.vertices, triangles=mesh.faces, kind="femur model")
    cloud = mesh.vertices[:40] + [0.0, 0.0, 400.0]
    write_vtk_polydata(tmp_path / "femur_cloud.vtk", cloud, scalars={"distance_mm": np.arange(40.0) / 10},
                       kind="femur cloud")

    def read(path):
        header, data, _, _ = read_polydata(path)
        return header, data

    header, model = read(tmp_path / "femur.vtk")
    assert "SPACE=LPS" in header                              # how Slicer 4.11+ knows the file's space
    pts = vtk_to_numpy(model.GetPoints().GetData()).astype(float)
    assert np.allclose(pts, to_lps(mesh.vertices), atol=1e-4) and np.allclose(pts[:, :2], -mesh.vertices[:, :2],
                                                                              atol=1e-4)
    assert model.GetNumberOfPolys() == len(mesh.faces)
    cells = vtk_to_numpy(model.GetPolys().GetData()).reshape(-1, 4)
    assert (cells[:, 0] == 3).all() and np.array_equal(cells[:, 1:], mesh.faces)
    header, cl = read(tmp_path / "femur_cloud.vtk")
    assert cl.GetNumberOfVerts() == 40 and cl.GetNumberOfPolys() == 0   # every point a vertex: Slicer shows it
    scalars = cl.GetPointData().GetScalars()
    assert scalars.GetName() == "distance_mm" and np.allclose(vtk_to_numpy(scalars), np.arange(40.0) / 10)
    with pytest.raises(InputError, match="no points"):
        write_vtk_polydata(tmp_path / "empty.vtk", np.zeros((0, 3)))
    with pytest.raises(InputError, match="triangle indices"):
        write_vtk_polydata(tmp_path / "bad.vtk", mesh.vertices[:3], triangles=[[0, 1, 5]])
    with pytest.raises(InputError, match="scalar"):
        write_vtk_polydata(tmp_path / "bad.vtk", cloud, scalars={"distance_mm": np.zeros(3)})


def test_markups_satisfy_the_schema_and_hold_lps(tmp_path):
    import jsonschema

    schema = json.loads(SCHEMA.read_text())
    nodes = [markup("Fiducial", "femur dl", [("knee_centre", np.array([1.0, 2.0, 3.0]), "confidence 0.80"),
                                             ("medial_epicondyle", np.array([-4.0, 5.0, 6.0]), "")], (1.0, 0.5, 0.0)),
             markup("Line", "femur dl whitesides_line", [("start", np.array([0.0, 0.0, 0.0]), ""),
                                                         ("end", np.array([0.0, 30.0, 5.0]), "")], (1.0, 0.5, 0.0))]
    path = write_markups(tmp_path / "femur_landmarks_camera.mrk.json", nodes)
    doc = json.loads(path.read_text())
    jsonschema.validate(doc, schema)
    assert "markups-schema-v1.0.0" in doc["@schema"]
    fid = doc["markups"][0]
    assert fid["coordinateSystem"] == "LPS" and fid["controlPoints"][0]["position"] == [-1.0, -2.0, 3.0]
    assert [c["label"] for c in fid["controlPoints"]] == ["knee_centre", "medial_epicondyle"]
    assert doc["markups"][1]["type"] == "Line" and len(doc["markups"][1]["controlPoints"]) == 2
    bad = dict(doc, markups=[dict(fid, coordinateSystem="XYZ")])
    with pytest.raises(jsonschema.ValidationError):            # the schema check is not vacuous
        jsonschema.validate(bad, schema)
    with pytest.raises(ValueError, match="two points"):
        markup("Line", "x", [("a", np.zeros(3), "")], (1.0, 1.0, 1.0))
    with pytest.raises(InputError, match="no markups"):
        write_markups(tmp_path / "empty.mrk.json", [])


def test_fcsv_reads_back_with_slicerio(tmp_path):
    import slicerio

    points = [("knee_centre", np.array([10.5, -20.25, 30.0]), "landmark file"),
              ("lateral_epicondyle", np.array([-1.0, 2.0, -3.0]), "")]
    path = write_fcsv(tmp_path / "femur_reference.fcsv", points)
    read = slicerio.read_markups_fcsv(str(path))
    (node,) = read["markups"]
    assert node["coordinateSystem"] == "LPS"
    got = {c["label"]: c["position"] for c in node["controlPoints"]}
    for label, p, _ in points:
        assert np.allclose(got[label], to_lps(p)[0], atol=1e-6)
    with pytest.raises(InputError, match="comma"):
        write_fcsv(tmp_path / "bad.fcsv", [("a,b", np.zeros(3), "")])
