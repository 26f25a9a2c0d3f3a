"""The robust point-to-plane ICP on the model's correspondence grid, the grid's lookups, tracking's
motion check, and the vectorized depth median, against hand values and their slow references."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from kneenav_pipeline.lib.camera import rotation_error_deg, translation_error_mm
from kneenav_pipeline.lib.depth_reads import depth_at
from kneenav_pipeline.lib.registration import RegistrationParams, prepare_model
from kneenav_pipeline.lib.registration.icp import IcpSettings, NearestSampleGrid, exp_twist, point_to_plane_icp
from kneenav_pipeline.lib.registration.tracking import frame_motion
from kneenav_pipeline.sim.bones import procedural_femur


def test_the_twist_exponential_is_rodrigues():
    x = np.array([0.1, -0.2, 0.3, 1.0, 2.0, 3.0])
    T = exp_twist(x)
    assert np.allclose(T[:3, :3], Rotation.from_rotvec(x[:3]).as_matrix(), atol=1e-12)
    assert np.allclose(T[:3, 3], x[3:]) and np.allclose(T[3], [0, 0, 0, 1])
    assert np.allclose(exp_twist(np.r_[0, 0, 0, 1.0, 2, 3]), np.r_[np.c_[np.eye(3), [1, 2, 3]], [[0, 0, 0, 1]]])


def test_the_grid_finds_the_nearest_sample_to_within_half_a_cell_diagonal():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 1, (3000, 3))
    pts = 40.0 * pts / np.linalg.norm(pts, axis=1, keepdims=True)          # a 40 mm sphere
    nrm = pts / 40.0
    tree = cKDTree(pts)
    grid = NearestSampleGrid(pts, nrm, tree)
    q = pts[rng.integers(0, 3000, 2000)] + rng.normal(0, 3, (2000, 3))
    idx, ok = grid.query(q, 8.0)
    d_true, _ = tree.query(q)
    d_grid = np.linalg.norm(q[ok] - pts[idx[ok]], axis=1)
    assert ok.mean() > 0.95 and (d_grid <= 8.0).all()
    assert (d_grid - d_true[ok] <= np.sqrt(3) * 1.5 + 1e-9).all()           # half a diagonal, both ways
    # a reach beyond the fine grid uses the 6 mm one, beyond 34.8 mm the KD-tree: the same answer
    far = np.array([[0.0, 0.0, 70.0], [0.0, 0.0, 200.0]])
    idx, ok = grid.query(far, 33.0)
    assert ok.tolist() == [True, False] and np.linalg.norm(far[0] - pts[idx[0]]) <= 33.0
    _, ok = grid.query(far, 500.0)
    assert ok.all()
    # distance to the tangent plane: a point 2 mm above the sphere reads 2 mm to within curvature
    above = 42.0 * nrm[:100]
    assert np.allclose(grid.plane_distance_mm(above, 6.0), 2.0, atol=0.2)
    assert np.isinf(grid.plane_distance_mm(np.array([[0.0, 0.0, 70.0]]), 6.0)).all()


@pytest.fixture(scope="module")
def femur_model():
    b = procedural_femur(np.random.default_rng(3))
    mesh = trimesh.Trimesh(b.vertices, b.faces)
    return b, prepare_model(mesh, RegistrationParams())


@pytest.mark.parametrize("coarse", [300, 0])
def test_icp_recovers_a_pose_8_degrees_and_6_mm_off(femur_model, coarse):
    b, model = femur_model
    rng = np.random.default_rng(1)
    # the distal half of the femur's samples, 1 mm noise, posed 400 mm in front of the camera
    V = model.points[model.points[:, 2] < model.points[:, 2].min() + 60]
    G = np.eye(4)
    G[:3, :3] = Rotation.from_euler("xyz", [100, 10, -20], degrees=True).as_matrix()
    G[:3, 3] = [10.0, -5.0, 400.0]
    scene = V @ G[:3, :3].T + G[:3, 3] + rng.normal(0, 0.5, V.shape)
    c = scene.mean(axis=0)
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(np.radians(8.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    D[:3, 3] = c - D[:3, :3] @ c + [4.0, -4.0, 2.0]
    settings = IcpSettings(tukey_k_mm=2.0, max_corr_mm=8.0, coarse_points=coarse)
    T = point_to_plane_icp(scene, model.grid, D @ G, settings)
    assert rotation_error_deg(T, G) < 0.5
    assert translation_error_mm(T, G, V.mean(axis=0)) < 0.5


def test_frame_motion_is_rotation_and_the_centroid_translation():
    T_prev = np.eye(4)
    T_prev[:3, 3] = [0, 0, 400]
    T = T_prev.copy()
    T[:3, :3] = Rotation.from_rotvec([0, 0, np.radians(5)]).as_matrix()     # 5 deg about the camera axis
    rot, trans = frame_motion(T, T_prev, np.array([0.0, 0.0, 400.0]))        # ... through the centroid
    assert rot == pytest.approx(5.0) and trans == pytest.approx(0.0, abs=1e-9)
    rot, trans = frame_motion(T, T_prev, np.array([10.0, 0.0, 400.0]))       # 10 mm off the axis
    assert trans == pytest.approx(2 * 10.0 * np.sin(np.radians(2.5)))


def test_depth_at_is_the_median_of_the_valid_window_values():
    rng = np.random.default_rng(0)
    d = rng.uniform(300, 500, (60, 80))
    d[rng.random(d.shape) < 0.5] = 0
    d[10:20, 10:20] = 0                                                       # a hole: no valid value
    uv = np.r_[rng.uniform(-3, 83, (3000, 2)), [[15.0, 15.0]]]
    got = depth_at(d, uv)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    for k in range(0, len(uv), 37):
        if not (0 <= u[k] < 80 and 0 <= v[k] < 60):
            assert np.isnan(got[k])
            continue
        win = d[np.clip(v[k] + np.arange(-2, 3), 0, 59)][:, np.clip(u[k] + np.arange(-2, 3), 0, 79)]
        valid = win[win > 0]
        assert (np.isnan(got[k]) and not len(valid)) or got[k] == pytest.approx(np.median(valid))
    assert np.isnan(got[-1])


def test_tracking_follows_a_small_motion_and_a_lost_track_falls_back_to_the_global_search():
    from kneenav_pipeline.lib.camera import Intrinsics
    from kneenav_pipeline.lib.registration import register
    from kneenav_pipeline.lib.registration.confidence import ConfidenceParams, stereo_sigma_mm
    from kneenav_pipeline.sim.views import render_depth_view

    b = procedural_femur(np.random.default_rng(1))
    mesh = trimesh.Trimesh(b.vertices, b.faces)
    intr = Intrinsics.from_hfov(848, 480, 87)
    knee = b.vertices[b.vertices[:, 2] < b.vertices[:, 2].min() + 80].mean(axis=0)
    conf = ConfidenceParams(sensor_sigma_mm=stereo_sigma_mm(intr.fx))
    view = render_depth_view(b.vertices, b.faces, np.random.default_rng(7), intr=intr, leak_fraction=0.1,
                             target_mm=knee, distance_mm=350.0)
    G = view.T_cam_model
    centre = G[:3, :3] @ knee + G[:3, 3]
    # the previous frame: the bone 2 deg and 2 mm away (a hand-held camera at 10 fps)
    prev = np.eye(4)
    prev[:3, :3] = Rotation.from_rotvec(np.radians(2.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    prev[:3, 3] = centre - prev[:3, :3] @ centre + [1.2, -1.2, 1.0]
    tracked = register(view.points_mm, mesh, init=prev @ G, depth_mm=view.depth_mm, intrinsics=view.intr,
                       confidence=conf)
    assert tracked.mode == "tracked" and tracked.success, tracked.reason
    assert rotation_error_deg(tracked.T_scene_model, G) < 3.0 and translation_error_mm(tracked.T_scene_model, G, knee) < 3.0
    assert "not searched" in tracked.evidence.rival
    # a previous pose 40 deg off: tracking fails its test, the global search finds the bone again
    far = np.eye(4)
    far[:3, :3] = Rotation.from_rotvec(np.radians(40.0) * np.array([1.0, 0.0, 0.0])).as_matrix()
    far[:3, 3] = centre - far[:3, :3] @ centre
    again = register(view.points_mm, mesh, init=far @ G, depth_mm=view.depth_mm, intrinsics=view.intr,
                     confidence=conf)
    assert again.mode == "global" and again.success, again.reason
    assert rotation_error_deg(again.T_scene_model, G) < 3.0
