"""The Slicer export of a materialized simulated session: the asset's folder, and the geometry as
Slicer would use it (the cloud in the camera frame, moved by the exported ITK transform, lands on
the exported model), read back only with VTK's and SimpleITK's readers."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.lib.layout import DataLayout
from kneenav_pipeline.lib.slicer_session import choose_frames, export_session
from tests.conftest import copy_root

SESSION = "s03"
SCHEMA = Path(__file__).resolve().parents[1] / "data" / "slicer" / "markups-schema-v1.0.0-constraints.json"


def _polydata(path: Path):
    from tests.vtk_reader import read_polydata

    return read_polydata(path)[2:]


def _cloud_to_model_mm(folder: Path, frame: int, bone: str) -> np.ndarray:
    """Distances (mm, LPS as the files hold it) of the exported cloud, moved by the exported
    transform as ITK applies it (camera -> model), to the exported model's surface."""
    import open3d as o3d
    import SimpleITK as sitk

    verts, faces = _polydata(folder / "models" / f"{bone}.vtk")
    cloud, _ = _polydata(folder / "frames" / f"{frame:06d}" / f"{bone}_cloud.vtk")
    tx = sitk.ReadTransform(str(folder / "frames" / f"{frame:06d}" / f"{bone}_T_cam_model.tfm"))
    moved = np.array([tx.TransformPoint(p.tolist()) for p in cloud])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(moved.astype(np.float32))).numpy()


def test_the_exported_cloud_moved_by_the_exported_transform_lands_on_the_model(ci_cohort_materialized, tmp_path):
    import jsonschema

    from kneenav_pipeline.lib.landmarks.stages import simulator_truth

    root = copy_root(ci_cohort_materialized, tmp_path / "data")
    layout = DataLayout(root)
    # the asset made its folder in the cohort run (frames that passed the success test), with a README
    asset_dir = layout.asset_dir("slicer_export", SESSION)
    assert (asset_dir / "README.txt").is_file() and "resampling direction" in (asset_dir / "README.txt").read_text()
    assert {p.name for p in (asset_dir / "models").iterdir()} == {"femur.vtk", "tibia.vtk"}
    # the geometry alone, free of the segmentation's and the global search's errors: clouds from the
    # simulator's true masks over the recorded depth, each pose the robust ICP from the true one (the
    # true pose itself sits 1-9 mm off these clouds: the ci sensor's noise and the moving camera's
    # depth-to-color delay shift them, which a converged registration absorbs)
    from kneenav_pipeline.lib.mesh import load_preop_meshes
    from kneenav_pipeline.lib.manifest import load_manifest
    from kneenav_pipeline.lib.pointcloud import extract_bone_clouds
    from kneenav_pipeline.lib.recording import recording_geometry
    from kneenav_pipeline.lib.registration import refine
    from kneenav_pipeline.lib.registration.model import prepare_model
    from kneenav_pipeline.lib.registration.params import RegistrationParams
    from kneenav_pipeline.lib.registration.session import read_ply_points

    frames = pd.read_parquet(layout.table_path("frames", SESSION))
    number = dict(zip(frames["frame_index"].astype(int), frames["color_frame_number"].astype(int)))
    truth = simulator_truth(layout, SESSION)
    true_masks = pd.DataFrame({"frame_index": frames["frame_index"].astype(int),
                               "mask_path": [str(truth[number[int(i)]][1]) for i in frames["frame_index"]]})
    clouds_dir = layout.asset_dir("bone_point_clouds", SESSION)
    depth, color, T_color_depth, scale = recording_geometry(pd.read_parquet(layout.table_path("recording", SESSION)))
    clouds = extract_bone_clouds(layout.asset_dir("frames", SESSION), frames, "/", true_masks, depth, color,
                                 T_color_depth, scale, clouds_dir / "truth", min_points=50)
    clouds["path"] = ["truth/" + p if p else "" for p in clouds["path"]]
    clouds.insert(0, "session", SESSION)
    clouds.to_parquet(layout.table_path("bone_point_clouds", SESSION))
    meshes = load_preop_meshes(load_manifest(layout.manifest_path(SESSION)), root)
    prepared, prm = {b: prepare_model(m) for b, m in meshes.items()}, RegistrationParams()
    regs = clouds.loc[clouds["path"] != "", ["frame_index", "bone", "path"]].copy()
    regs["T_cam_model"] = [refine.icp(read_ply_points(clouds_dir / r.path)[0], prepared[r.bone],
                                      truth[number[int(r.frame_index)]][0][r.bone], prm).reshape(-1).tolist()
                           for r in regs.itertuples()]
    regs["success"], regs["reason"], regs["inlier_ratio"], regs["rmse_mm"] = True, "", 1.0, 0.0
    regs.to_parquet(layout.table_path("bone_registrations", SESSION))
    out = tmp_path / "slicer"
    res = export_session(layout, SESSION, out, frames="all", log=lambda m: None)
    assert res.frames == sorted(set(regs["frame_index"].astype(int))) and res.frames
    medians, direct = {}, {}
    pose = {(int(r.frame_index), r.bone): (np.asarray(r.T_cam_model).reshape(4, 4), r.path) for r in regs.itertuples()}
    for fi in res.frames:
        for bone in ("femur", "tibia"):
            if (out / "frames" / f"{fi:06d}" / f"{bone}_cloud.vtk").is_file():
                medians.setdefault(bone, []).append(float(np.median(_cloud_to_model_mm(out, fi, bone))))
                T, path = pose[(fi, bone)]
                direct.setdefault(bone, []).append(float(np.median(prepared[bone].surface_distance_mm(
                    T, read_ply_points(clouds_dir / path)[0]))))
    assert medians.get("femur"), "no femur cloud exported"
    for bone, m in medians.items():
        # the files carry the registration exactly: the same distances as in our own frames
        np.testing.assert_allclose(m, direct[bone], atol=0.05, err_msg=bone)
    # the test, under 1 mm on a simulated session: the femur's median frame; the tibia seen
    # end-on under the femur in the gap view lets the ICP from the truth slide up to 8 mm along its
    # plateau in some frames (2 of 4 on 2026-12-21), so there the frames where it held
    assert np.median(medians["femur"]) < 1.0, medians["femur"]
    assert "tibia" not in medians or min(medians["tibia"]) < 1.0, medians["tibia"]
    # the landmark files: every route that exists, valid, the reference in LPS
    schema = json.loads(SCHEMA.read_text())
    files = sorted(out.rglob("*.mrk.json"))
    assert files
    for f in files:
        jsonschema.validate(json.loads(f.read_text()), schema)
    camera = json.loads((out / "frames" / f"{res.frames[0]:06d}" / "femur_landmarks_camera.mrk.json").read_text())
    names = {m["name"].split(" ")[1] for m in camera["markups"]}
    assert {"reference", "geometric"} <= names
    # the geometric route (posed by the exported registration) is within a few mm of the reference
    # (posed by the truth), landmark by landmark
    ref = {m["name"]: m for m in camera["markups"] if " reference" in m["name"]}
    for m in camera["markups"]:
        if " geometric" in m["name"]:
            twin = ref[m["name"].replace("geometric", "reference")]
            gap = np.linalg.norm(np.subtract([c["position"] for c in m["controlPoints"]],
                                             [c["position"] for c in twin["controlPoints"]]), axis=1)
            assert gap.max() < 15.0, (m["name"], gap)


def test_frame_choice_and_its_errors():
    regs = pd.DataFrame({"frame_index": [0, 0, 1, 2], "bone": ["femur", "tibia", "femur", "femur"],
                         "success": [False, True, False, True]})
    assert choose_frames(regs, "all") == [0, 1, 2]
    assert choose_frames(regs, "successful") == [0, 2]
    assert choose_frames(regs, "2,0") == [0, 2]
    with pytest.raises(InputError, match="frame\\(s\\) 7 not registered"):
        choose_frames(regs, "0,7")
    with pytest.raises(InputError, match="expected all, successful"):
        choose_frames(regs, "first")


def test_a_session_without_registrations_is_a_clear_error_and_keeps_the_old_export(tmp_path, layout, write_session):
    write_session("s01")
    old = tmp_path / "old_export"
    old.mkdir()
    (old / "README.txt").write_text("previous export")
    with pytest.raises(InputError, match="no bone_registrations table"):
        export_session(layout, "s01", old)
    assert (old / "README.txt").read_text() == "previous export"
