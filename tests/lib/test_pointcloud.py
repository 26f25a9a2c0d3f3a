"""Depth-to-color alignment and bone clouds: exact on synthetic geometry, and against the
simulator's ground truth (posed pre-op femur)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from kneenav_pipeline.lib.camera import Intrinsics, make_T
from kneenav_pipeline.lib.manifest import load_manifest
from kneenav_pipeline.lib.pointcloud import (align_depth_to_color, bone_clouds, clean_cloud,
                                             depth_points_in_color, write_ply)
from kneenav_pipeline.lib.recording import open_recording
from tests.sim.conftest import sim_bag  # noqa: F401


def test_plane_aligns_to_its_depth_and_the_nearest_surface_wins():
    depth = Intrinsics.from_hfov(80, 60, 80)
    color = Intrinsics.from_hfov(160, 120, 70)
    raw = np.full((60, 80), 500, np.uint16)
    raw[20:40, 30:50] = 300                         # a nearer box in front of the plane
    T = make_T(t=[-15.0, 0, 0])
    aligned = align_depth_to_color(raw, 0.001, depth, color, T)
    assert aligned.shape == (120, 160)
    vals = aligned[aligned > 0]
    assert set(np.unique(np.round(vals))) <= {300.0, 500.0}
    dc = depth_points_in_color(raw, 0.001, depth, color, T)
    # points of the plane hidden behind the box (from the color camera) are not visible
    hidden = (np.abs(dc.points_mm[:, 2] - 500) < 1) & ~dc.visible & (dc.pixel >= 0)
    assert hidden.any() and dc.visible[np.abs(dc.points_mm[:, 2] - 300) < 1].all()


def test_femur_cloud_lies_on_the_posed_preop_femur(sim_bag, tmp_path):
    import open3d as o3d
    import trimesh

    root, row = sim_bag
    s = row["session"]
    gt_dir = root / "sim" / s / "ground_truth"
    gt = pd.read_parquet(gt_dir / "frames.parquet").set_index("frame_number")
    m = load_manifest(root / "sessions" / f"{s}.yaml")
    mesh = trimesh.load(root / m.preop.femur.path, force="mesh")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    dists = []
    with open_recording(row["recording"]) as rec:
        for f in rec.iter_depth():
            if f.frame_number % 4:
                continue
            mask = cv2.imread(str(gt_dir / "masks" / f"{f.frame_number:06d}.png"), cv2.IMREAD_UNCHANGED)
            dc = depth_points_in_color(f.pixels, rec.depth_scale_m, rec.depth, rec.color, rec.T_color_depth)
            femur = bone_clouds(dc, mask)["femur"]
            if len(femur) < 50:
                continue
            pts, normals = clean_cloud(femur)
            assert (np.sum(normals * -pts, axis=1) >= 0).all()          # normals face the camera
            T_cam_model = np.asarray(gt.loc[f.frame_number, "T_cam_femur"]).reshape(4, 4)
            in_model = (pts - T_cam_model[:3, 3]) @ T_cam_model[:3, :3]
            d = scene.compute_distance(o3d.core.Tensor(in_model.astype(np.float32))).numpy()
            dists.append(np.median(d))
            write_ply(tmp_path / "femur.ply", pts, normals)
    print(f"femur cloud to posed pre-op femur: median distances {np.round(dists, 2).tolist()} mm")
    assert len(dists) >= 2
    # D435 noise at ~30-40 cm is about 1 mm; boundary leaks are removed by the z-buffer and cleaning
    assert np.median(dists) < 2.0
    back = o3d.io.read_point_cloud(str(tmp_path / "femur.ply"))
    assert len(back.points) == len(pts) and back.has_normals()
