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
from kneenav_pipeline.lib.depth_reads import WindowMedianDepth, depth_at, evidence_grid
from kneenav_pipeline.lib.pointcloud import align_depth_to_color, bone_clouds, clean_cloud, depth_points_in_color, write_ply
from kneenav_pipeline.lib.recording import open_recording
from kneenav_pipeline.sim.occluder import leaked_points, occluder_scene
from tests.sim.conftest import sim_bag  # noqa: F401


def test_plane_aligns_to_its_depth_and_the_nearest_surface_wins():
    depth = Intrinsics.from_hfov(80, 60, 80)
    color = Intrinsics.from_hfov(160, 120, 70)
    raw, T, sees_square = occluder_scene(depth, color, baseline_mm=15.0)
    aligned = align_depth_to_color(raw, 0.001, depth, color, T)
    assert aligned.shape == (120, 160)
    vals = aligned[aligned > 0]
    assert set(np.unique(np.round(vals))) <= {350.0, 600.0}
    dc = depth_points_in_color(raw, 0.001, depth, color, T)
    # the plane's points hidden from the color camera are exactly those on pixels where it sees the
    # square (up to the square's outline, a pixel wide); the square's own points all stay visible
    plane = (np.abs(dc.points_mm[:, 2] - 600) < 1) & (dc.pixel >= 0)
    behind = sees_square.ravel()[np.maximum(dc.pixel, 0)]
    outline = (cv2.dilate(sees_square.astype(np.uint8), np.ones((3, 3), np.uint8))
               - cv2.erode(sees_square.astype(np.uint8), np.ones((3, 3), np.uint8))).ravel()[np.maximum(dc.pixel, 0)] > 0
    hidden = plane & ~dc.visible
    assert hidden.sum() >= 8          # the 15 mm baseline hides an 8-point band of the plane here
    assert not (hidden & ~behind & ~outline).any() and not (plane & behind & ~outline & dc.visible).any()
    assert dc.visible[np.abs(dc.points_mm[:, 2] - 350) < 1].all()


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


@pytest.mark.parametrize("depth_size, color_size", [((424, 240), (640, 360)), ((848, 480), (1920, 1080))])
def test_no_background_point_leaks_through_an_occluder(depth_size, color_size):
    # the color image has 2.3x (demo) and 5.1x (full preset) the depth image's pixels: each depth
    # point must hide the color pixels of its whole footprint, not one
    depth = Intrinsics.from_hfov(*depth_size, 87)
    color = Intrinsics.from_hfov(*color_size, 69)
    raw, T, sees_box = occluder_scene(depth, color)
    dc = depth_points_in_color(raw, 0.001, depth, color, T)
    plane = np.abs(dc.points_mm[:, 2] - 600) < 1
    inside = dc.pixel >= 0
    assert leaked_points(dc, sees_box) == 0
    if color_size == (1920, 1080):      # one color pixel per point lets the plane through the box here
        naive = depth_points_in_color(raw, 0.001, depth, color, T, footprints=False)
        assert leaked_points(naive, sees_box) > 20
    # the box's points stay visible where the color camera sees it, and the plane beside it too
    assert dc.visible[~plane & inside].mean() > 0.99
    assert dc.visible[plane & inside & ~sees_box.ravel()[np.maximum(dc.pixel, 0)]].mean() > 0.95
    # the aligned depth puts the box, never the plane, where the color camera sees the box (2 px in
    # from its outline: footprints are rounded to whole pixels); one pixel per visible point, so at
    # 5.1x the color pixels most of the box's pixels are holes, which depth_at's median fills
    aligned = align_depth_to_color(raw, 0.001, depth, color, T)
    inner = cv2.erode(sees_box.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    drawn = aligned[inner][aligned[inner] > 0]
    assert len(drawn) > 100 and (np.abs(drawn - 350) < 1).all()


def test_the_depth_roi_of_a_mask_box_gives_the_same_bone_clouds_as_the_whole_frame():
    """Only the depth pixels that can land in (or hide) the mask's box are projected: with the color
    camera on either side, and a near occluder whose parallax is the largest, the clouds are the
    same points as from the whole frame."""
    from kneenav_pipeline.lib.pointcloud import bone_clouds, depth_points_in_color, depth_roi_for_color_box, nonzero_box

    depth, color = Intrinsics.from_hfov(320, 180, 87), Intrinsics.from_hfov(480, 270, 69)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:180, 0:320]
    mask = np.zeros((270, 480), np.uint8)
    mask[80:170, 170:270] = 1
    mask[170:220, 200:250] = 2
    assert nonzero_box(mask) == (170, 80, 269, 219) and nonzero_box(np.zeros((4, 4))) is None
    for tx in (-15.0, 15.0):
        T = np.eye(4)
        T[0, 3] = tx
        z = 400 + 60 * np.sin(xx / 25.0) + 40 * np.cos(yy / 20.0) + rng.normal(0, 1, (180, 320))
        z[70:100, 150:180] = 150.0                         # a hand near the camera
        raw = z.astype(np.uint16)
        raw[rng.random(raw.shape) < 0.05] = 0
        roi = depth_roi_for_color_box(nonzero_box(mask), depth, color, T)
        assert (roi[2] - roi[0] + 1) * (roi[3] - roi[1] + 1) < 0.6 * raw.size
        full = bone_clouds(depth_points_in_color(raw, 0.001, depth, color, T), mask)
        part = bone_clouds(depth_points_in_color(raw, 0.001, depth, color, T, roi_depth=roi), mask)
        for bone in ("femur", "tibia"):
            assert len(full[bone]) > 100
            assert np.array_equal(np.sort(full[bone], axis=0), np.sort(part[bone], axis=0))


def test_clean_cloud_voxels_make_the_density_physical():
    rng = np.random.default_rng(1)
    uv = rng.uniform(-20, 20, (40000, 2))                 # a 40 mm patch sampled 0.2 mm apart
    pts = np.c_[uv, 400 + 0.01 * uv[:, 0] ** 2 + rng.normal(0, 0.3, len(uv))]
    dense, _ = clean_cloud(pts, voxel_mm=0)
    voxel, normals = clean_cloud(pts, voxel_mm=1.0)
    assert len(dense) > 35000 and 1200 < len(voxel) < 4000
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0) and (normals[:, 2] < 0).mean() > 0.95


def test_the_evidence_grid_is_the_color_camera_at_the_depth_sensors_width():
    depth = Intrinsics.from_hfov(848, 480, 87)
    full = Intrinsics(1920, 1080, 1380.0, 1381.0, 959.5, 539.5)
    grid = evidence_grid(full, depth)
    assert (grid.width, grid.height) == (848, 477)
    f = 848 / 1920
    assert (grid.fx, grid.fy) == pytest.approx((1380.0 * f, 1381.0 * f))
    # pixel centres map about pixel corners: the centre of the image stays the centre
    assert (grid.ppx, grid.ppy) == pytest.approx((423.5, (540 * f) - 0.5))
    # a point projects to the same place in the image, in the grid's pixels
    p = np.array([[30.0, -20.0, 400.0]])
    assert (grid.project(p)[0] + 0.5) == pytest.approx((full.project(p)[0] + 0.5) * f)
    demo = Intrinsics.from_hfov(640, 360, 69)
    assert evidence_grid(demo, depth) is demo       # already coarser: kept
    with pytest.raises(ValueError):
        full.scaled(0)


def test_window_medians_kept_per_frame_equal_depth_at():
    rng = np.random.default_rng(3)
    depth_mm = rng.uniform(300, 500, (60, 80)).astype(np.float32)
    depth_mm[rng.random(depth_mm.shape) < 0.4] = 0          # holes
    depth_mm[10:20, 10:20] = 0                                # a hole no window fills
    kept = WindowMedianDepth(depth_mm)
    for _ in range(3):                                        # overlapping reads, as poses make them
        uv = np.column_stack([rng.uniform(-5, 85, 500), rng.uniform(-5, 65, 500)])
        np.testing.assert_array_equal(depth_at(kept, uv), depth_at(depth_mm, uv))
    assert np.isnan(depth_at(kept, np.array([[15.0, 15.0], [-3.0, 5.0]]))).all()
    # by hand: the median of the valid values of a 5x5 window
    win = depth_mm[28:33, 38:43]
    assert depth_at(kept, np.array([[40.0, 30.0]]))[0] == pytest.approx(np.median(win[win > 0]))


def test_depth_aligned_on_demand_reads_as_the_whole_frames_alignment():
    """Reads spread over a frame, each growing the aligned box, with the color camera on either
    side and a near occluder: every value as from the whole frame's alignment."""
    from kneenav_pipeline.lib.depth_reads import AlignedDepthOnDemand

    depth, color = Intrinsics.from_hfov(320, 180, 87), Intrinsics.from_hfov(640, 360, 69)
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0:180, 0:320]
    for tx in (-15.0, 15.0):
        T = np.eye(4)
        T[0, 3] = tx
        z = 400 + 60 * np.sin(xx / 25.0) + 40 * np.cos(yy / 20.0) + rng.normal(0, 1, (180, 320))
        z[70:100, 150:180] = 150.0
        raw = z.astype(np.uint16)
        raw[rng.random(raw.shape) < 0.3] = 0
        whole = align_depth_to_color(raw, 0.001, depth, color, T)
        lazy = AlignedDepthOnDemand(raw, 0.001, depth, color, T)
        centre = np.array([300.0, 180.0])
        for spread in (5, 20, 60, 200):                  # later reads fall outside the box
            uv = centre + rng.normal(0, spread, (40, 2))
            np.testing.assert_array_equal(depth_at(lazy, uv), depth_at(whole, uv))
