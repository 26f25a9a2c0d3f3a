"""The rival margin: a pose that a distinct pose fits about as well is refused, unless tracking
rules the rival out; a better rival is found."""

from functools import partial

import numpy as np
import pytest
import trimesh

from dataclasses import replace

from kneenav_pipeline.lib.camera import Intrinsics, rotation_error_deg, translation_error_mm, turn_about
from kneenav_pipeline.lib.registration import RegistrationParams, prepare_model, register
from kneenav_pipeline.lib.registration.scene import prepare_scene
from kneenav_pipeline.lib.registration.confidence import ConfidenceParams, depth_noise_params, pose_evidence
from kneenav_pipeline.lib.registration.rivals import rival_starts, strongest_rival
from kneenav_pipeline.sim.bones import procedural_femur
from kneenav_pipeline.sim import views

# depth views at the thesis's (and the demo's) 848x480, and the success test with that camera's noise
INTR = Intrinsics.from_hfov(848, 480, 87)
render_depth_view = partial(views.render_depth_view, intr=INTR)
CONF = ConfidenceParams(**depth_noise_params(INTR.fx))


def test_rival_starts_turn_about_the_ray_the_long_axis_and_their_normal():
    pts = np.random.default_rng(0).normal(0, 1, (2000, 3)) * [80.0, 10.0, 5.0]     # long along model x
    T = np.eye(4)
    T[:3, 3] = [0, 0, 400]
    centre = np.array([0.0, 0.0, 400.0])
    starts = dict(rival_starts(T, pts, centre, perturb_deg=10.0))
    assert len(starts) == 9
    for name, S in starts.items():
        assert np.allclose(S[:3, :3] @ S[:3, :3].T, np.eye(3), atol=1e-9)            # proper rotations
        assert rotation_error_deg(S, T) == pytest.approx(180.0 if name.startswith("180") else 10.0, abs=1e-6)
        assert np.allclose(S[:3, :3] @ (centre - T[:3, 3]) + S[:3, 3], centre)        # about the centroid
    # the long axis (model x = camera x, across the ray) stays; the ray (camera z) turns round
    R = starts["180 deg about the long axis"][:3, :3]
    assert np.allclose(R @ [1, 0, 0], [1, 0, 0], atol=0.01) and np.allclose(R @ [0, 0, 1], [0, 0, -1], atol=0.01)


def test_register_refuses_a_pose_that_a_symmetric_bone_makes_ambiguous():
    """The rival margin on its own: the ideal sensor (no device error to shift the true pose) and
    no predicted-error limit (which refuses this smooth ellipsoid's loose rotation anyway)."""
    # an ellipsoid of bone size, seen along its middle axis: 180 deg about the ray maps it onto itself
    ell = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    ell.apply_scale([25.0, 35.0, 60.0])
    view = render_depth_view(ell.vertices, ell.faces, np.random.default_rng(5), distance_mm=300.0,
                             leak_fraction=0.1, view_dir=np.array([0.0, 1.0, 0.0]), target_mm=np.zeros(3),
                             max_occluded=0.0, sensor_model="ideal")
    conf = replace(CONF, max_predicted_rot_deg=np.inf)
    model = prepare_model(ell, RegistrationParams())
    truth = pose_evidence(view.T_cam_model, view.points_mm, model,
                          depth_mm=view.depth_mm, intr=view.intr, params=conf)
    assert truth.accepted                   # free space and support alone accept the true pose ...
    reg = register(view.points_mm, ell, depth_mm=view.depth_mm, intrinsics=view.intr, confidence=conf)
    assert not reg.success and "ambiguous" in reg.reason, reg.reason     # ... but a distinct pose fits as well
    assert reg.evidence.rival_ratio >= conf.max_rival_ratio
    off = replace(conf, max_rival_ratio=np.inf)   # without the margin the pose passes
    assert register(view.points_mm, ell, depth_mm=view.depth_mm, intrinsics=view.intr, confidence=off).success
    # tracking: the previous frame's pose rules out the 180 deg counterpart (a bone does not turn
    # that far in a frame), and a tracked pose faces no rival search (tracking.py's rule): it stays
    # in the true pose's basin. This smooth ellipsoid's rotation about the ray is loose: robust ICP
    # from the truth settles 3.6 deg off it (Open3D's ICP too, measured), which the rival search,
    # before that rule, pulled back within 3 deg.
    tracked = register(view.points_mm, ell, init=view.T_cam_model, depth_mm=view.depth_mm, intrinsics=view.intr,
                       confidence=conf)
    assert tracked.mode == "tracked" and tracked.success and "not searched" in tracked.evidence.rival
    assert rotation_error_deg(tracked.T_scene_model, view.T_cam_model) < 5.0


def test_the_rival_search_finds_the_true_pose_from_a_pose_ten_degrees_off():
    b = procedural_femur(np.random.default_rng(4))
    mesh = trimesh.Trimesh(b.vertices, b.faces)
    V = np.asarray(mesh.vertices)
    knee = V[V[:, 2] < V[:, 2].min() + 80].mean(axis=0)
    prm = RegistrationParams()
    model = prepare_model(mesh, prm)
    view = render_depth_view(mesh.vertices, mesh.faces, np.random.default_rng(21), leak_fraction=0.2,
                             target_mm=knee, view_dir=np.array([0.2, 1.0, -0.3]), max_occluded=0.0)
    c = view.points_mm.mean(axis=0)
    conf = CONF
    off = turn_about(view.T_cam_model, view.T_cam_model[:3, 2], 10.0, c)         # 10 deg about the femur's long axis
    ev = pose_evidence(off, view.points_mm, model, depth_mm=view.depth_mm,
                       intr=view.intr, params=CONF)
    scene_pts, _ = prepare_scene(view.points_mm, None, prm.voxel_mm)
    rival = strongest_rival(off, ev, view.points_mm, scene_pts, model, prm, conf, depth_mm=view.depth_mm,
                            intr=view.intr)
    assert rival is not None and rival.ratio > 1.0                          # it explains the depth better
    # back in the true pose's basin, within what the realistic sensor allows (half the 10 deg offset)
    assert rotation_error_deg(rival.T_scene_model, view.T_cam_model) < 5.0
    assert translation_error_mm(rival.T_scene_model, view.T_cam_model, b.landmarks["knee_centre"]) < 5.0
    # and the true pose itself: no rival in another basin comes close. (Under the realistic sensor
    # the pose that best explains the measured depth lies a few degrees off the truth, in its basin.)
    ev_true = pose_evidence(view.T_cam_model, view.points_mm, model,
                            depth_mm=view.depth_mm, intr=view.intr, params=CONF)
    r_true = strongest_rival(view.T_cam_model, ev_true, view.points_mm, scene_pts, model, prm, conf,
                             depth_mm=view.depth_mm, intr=view.intr)
    assert r_true is None or r_true.ratio < conf.max_rival_ratio or (
        rotation_error_deg(r_true.T_scene_model, view.T_cam_model) < 5.0
        and translation_error_mm(r_true.T_scene_model, view.T_cam_model, b.landmarks["knee_centre"]) < 5.0)
