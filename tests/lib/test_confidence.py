"""The registration success test: correct poses under leaks accepted, wrong ones refused."""

from functools import partial

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from kneenav_pipeline.lib.camera import Intrinsics, rotation_error_deg, translation_error_mm
from kneenav_pipeline.lib.registration import RegistrationParams, prepare_model, register
from kneenav_pipeline.lib.registration.refine import icp
from kneenav_pipeline.lib.registration.scene import prepare_scene
from kneenav_pipeline.lib.registration.confidence import ConfidenceParams, depth_noise_params, pose_evidence, rasterize_depth, virtual_camera
from kneenav_pipeline.sim.bones import procedural_femur
from kneenav_pipeline.sim import views

# depth views at the thesis's (and the demo's) 848x480, and the success test with that camera's noise
INTR = Intrinsics.from_hfov(848, 480, 87)
render_depth_view = partial(views.render_depth_view, intr=INTR)
CONF = ConfidenceParams(**depth_noise_params(INTR.fx))


@pytest.fixture(scope="module")
def femur():
    b = procedural_femur(np.random.default_rng(4))
    mesh = trimesh.Trimesh(b.vertices, b.faces)
    V = np.asarray(mesh.vertices)
    knee = V[V[:, 2] < V[:, 2].min() + 80].mean(axis=0)
    return mesh, knee, prepare_model(mesh, RegistrationParams())


def _about(T, R, c):
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, c - R @ c
    return M @ T


def _evidence(T, view, model):
    return pose_evidence(T, view.points_mm, model, depth_mm=view.depth_mm,
                         intr=view.intr, params=CONF)


def test_correct_pose_with_30_percent_leaks_is_accepted_where_the_thesis_rule_refuses(femur):
    mesh, knee, model = femur
    view = render_depth_view(mesh.vertices, mesh.faces, np.random.default_rng(11), leak_fraction=0.3,
                             target_mm=knee, view_dir=np.array([0.2, 1.0, -0.3]))
    reg = register(view.points_mm, mesh, depth_mm=view.depth_mm, intrinsics=view.intr, confidence=CONF)
    rot = rotation_error_deg(reg.T_scene_model, view.T_cam_model)
    trans = translation_error_mm(reg.T_scene_model, view.T_cam_model, knee)        # at the distal femur
    assert rot < 3.0 and trans < 3.0            # the clinical requirement (the sensor costs about 1-2 deg)
    assert reg.success and not reg.thesis_success and reg.inlier_ratio < 0.8
    assert reg.evidence.violation_ratio < 0.01 and reg.evidence.consistent_ratio > 0.5


def test_ten_degrees_off_on_a_smooth_patch_with_a_high_inlier_ratio_is_refused(femur):
    mesh, knee, model = femur
    view = render_depth_view(mesh.vertices, mesh.faces, np.random.default_rng(12), leak_fraction=0.0,
                             patch_radius_mm=20.0, target_mm=knee, view_dir=np.array([0.0, 1.0, -0.6]))
    c = view.points_mm.mean(axis=0)
    # the correct pose is the one that fits this camera's depth: the truth refined by register()
    # (the device's own flatness and scale error put the measured surface a millimetre or two off
    # the true one, so the truth itself sees through it in places)
    correct = register(view.points_mm, mesh, init=view.T_cam_model, depth_mm=view.depth_mm, intrinsics=view.intr,
                       confidence=CONF)
    assert correct.success and rotation_error_deg(correct.T_scene_model, view.T_cam_model) < 3.0, correct.reason
    # spin it 10 deg about the patch's own normal: the smooth patch still lies on the surface
    _, _, vt = np.linalg.svd(view.points_mm - c)
    T = _about(correct.T_scene_model, Rotation.from_rotvec(vt[2] * np.radians(10)).as_matrix(), c)
    assert rotation_error_deg(T, correct.T_scene_model) == pytest.approx(10.0, abs=1e-6)
    ev = _evidence(T, view, model)
    assert ev.support >= 0.8                      # the thesis rule would accept this pose
    assert not ev.accepted and ("sees through" in ev.reason or "confirms" in ev.reason), ev


def test_flipped_symmetric_pose_is_refused(femur):
    mesh, knee, model = femur
    view = render_depth_view(mesh.vertices, mesh.faces, np.random.default_rng(13), leak_fraction=0.1,
                             target_mm=knee, view_dir=np.array([0.1, 1.0, -0.2]))
    prm = RegistrationParams()
    c = view.points_mm.mean(axis=0)
    scene_pts, _ = prepare_scene(view.points_mm, None, prm.voxel_mm)
    flipped = icp(scene_pts, model, _about(view.T_cam_model, Rotation.from_rotvec(c / np.linalg.norm(c) * np.pi)
                                            .as_matrix(), c), prm)
    assert rotation_error_deg(flipped, view.T_cam_model) > 90
    ev = _evidence(flipped, view, model)
    assert not ev.accepted and ev.violation_ratio > 0.05


def test_cloud_only_evidence_and_the_bad_input_guards():
    pts = np.random.default_rng(0).normal([0, 0, 400], [20, 20, 2], (500, 3))
    intr = virtual_camera(pts)
    depth = rasterize_depth(pts, intr)
    assert depth.shape == (intr.height, intr.width) and (depth > 0).sum() > 100
    assert np.abs(depth[depth > 0] - 400).max() < 10
    # a pose that puts the model behind the camera tests no pixel: refused with the reason
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=30.0)
    model = prepare_model(mesh, RegistrationParams())
    T = np.eye(4)
    T[2, 3] = -500.0
    ev = pose_evidence(T, pts, model)
    assert not ev.accepted and "fewer than" in ev.reason


def test_the_box_rendering_reads_the_pixels_of_the_whole_image(femur):
    """``render_model`` renders the model's projected box; its eroded pixels are the whole image's
    (cv2.erode then np.nonzero), in the same order, the box inside the image and at its edges."""
    import cv2

    from kneenav_pipeline.lib.registration.model import model_depth, render_model

    mesh, knee, model = femur
    view = render_depth_view(mesh.vertices, mesh.faces, np.random.default_rng(14), target_mm=knee,
                             view_dir=np.array([0.1, 1.0, -0.2]))
    for knee_u, margin in ((None, 3), (None, 0), (10.0, 2), (838.0, 7)):   # as seen; at the left / right edge
        T = view.T_cam_model.copy()
        if knee_u is not None:          # moved sideways until the knee centre projects at column knee_u
            p = T[:3, :3] @ knee + T[:3, 3]
            T[0, 3] += (knee_u - INTR.project(p[None])[0, 0]) * p[2] / INTR.fx
        rendered = render_model(model.raycaster, T, INTR, model.bbox, 70.0, with_normals=True)
        zm, normals = model_depth(model.raycaster, T, INTR, model.bbox, 70.0, with_normals=True)
        assert zm.shape == (480, 848) and (zm > 0).sum() > 1000
        full = zm if not margin else np.where(
            cv2.erode((zm > 0).astype(np.uint8), np.ones((2 * margin + 1,) * 2, np.uint8)) > 0, zm, 0)
        v, u = np.nonzero(full > 0)
        got_u, got_v = rendered.pixels(margin)
        np.testing.assert_array_equal(got_u, u)
        np.testing.assert_array_equal(got_v, v)
        np.testing.assert_array_equal(rendered.depth_at(u, v), zm[v, u])
        np.testing.assert_array_equal(rendered.normals_at(u, v), normals[v, u])
        if knee_u is not None:
            assert rendered.box[0] == 0 if knee_u < 424 else rendered.box[2] == 847     # the box at the edge
    assert model.view(T, INTR, 70.0) is model.view(T, INTR, 70.0)     # a pose rendered once
