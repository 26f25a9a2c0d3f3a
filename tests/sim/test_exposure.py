"""The simulated TKA exposure: the tibia shows as in a real arthrotomy (plateau and anterior rim,
partly under the menisci and fat pad), and the knee-scene views the benches register."""

import numpy as np
import pytest

from kneenav_pipeline.lib.camera import Intrinsics, invert_T
from kneenav_pipeline.sim.bones import procedural_knee
from kneenav_pipeline.sim.knee_views import knee_depth_views
from kneenav_pipeline.sim.render import FrameRenderer, labels_from_hits
from kneenav_pipeline.sim.scene import KneeScene


def _scene(seed: int) -> KneeScene:
    femur, tibia = procedural_knee(seed, "left" if seed % 2 else "right", "F" if seed % 3 else "M")
    return KneeScene(femur, tibia, rng=np.random.default_rng(seed), seconds=10.0, flexion_deg=(70.0, 100.0),
                     camera_distance_mm=(250.0, 600.0), marker_ids={"femur": 0, "tibia": 1},
                     dictionary="DICT_4X4_50", marker_size_mm=20.0, occluders=False)


def test_the_tibia_is_exposed_in_nearly_every_frame_at_a_third_of_the_femur():
    intr = Intrinsics.from_hfov(320, 180, 69)
    ratios, present, soft = [], [], 0
    for seed in (1, 2, 3):
        scene = _scene(seed)
        r = FrameRenderer(scene)
        for t in np.linspace(0, 10, 6):
            rc, active = r.build(float(t))
            hits = r.cast(rc, intr, scene.T_world_cam(float(t)))
            lab = labels_from_hits(hits.obj, active)
            femur, tibia = int((lab == 1).sum()), int((lab == 2).sum())
            ratios.append(tibia / max(femur, 1))
            present.append(tibia >= 20)
            names = {active[i][0].name for i in np.unique(hits.obj[hits.obj >= 0])}
            soft += bool(names & {"meniscus_0", "meniscus_1", "fat_pad"})
    assert 0.15 <= np.median(ratios) <= 0.6, np.round(ratios, 3)
    # the side stations of the camera path (:mod:`kneenav_pipeline.sim.camera_path`) can look past
    # the tibia behind the femoral condyles
    assert np.mean(present) >= 0.9
    assert soft >= 0.8 * len(ratios)          # the menisci or the fat pad are in view, unlabelled


def test_subjects_differ_in_exposure_and_the_tibia_slides_through_the_session():
    a, b = _scene(1), _scene(2)
    assert a.exposure != b.exposure
    lo = min(a.subluxation_mm(t) for t in np.linspace(0, 10, 41))
    hi = max(a.subluxation_mm(t) for t in np.linspace(0, 10, 41))
    assert lo < 0.5 and hi > 1.5
    # the retractor's pull comes and goes; the distal view pulls the tibia further forward
    from kneenav_pipeline.sim.camera_path import DISTAL_SUBLUXATION_MM

    assert hi <= a.exposure["subluxation_mm"] + DISTAL_SUBLUXATION_MM + 1e-9
    anterior = [a.subluxation_mm(t) for t in np.linspace(0, 10, 41) if a.station(t)["subluxation"] == 0.0]
    assert anterior and max(anterior) <= a.exposure["subluxation_mm"] + 1e-9


@pytest.mark.parametrize("bone", ["tibia", "femur"])
def test_knee_views_lie_on_the_posed_bone(bone):
    import open3d as o3d

    femur, tibia = procedural_knee(4, "right", "M")
    model = tibia if bone == "tibia" else femur
    views = knee_depth_views(femur, tibia, bone, 3, 4, intr=Intrinsics.from_hfov(424, 240, 87), leak_fraction=0.0,
                             min_pixels=50, sensor_model="ideal")
    assert views
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(model.vertices.astype(np.float32)), o3d.core.Tensor(model.faces.astype(np.uint32)))
    for v in views:
        T_model_cam = invert_T(v.T_cam_model)
        p = v.points_mm @ T_model_cam[:3, :3].T + T_model_cam[:3, 3]
        dist = rc.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()
        # the ideal sensor (the D435's own scale error would move the surface by 1-2 % of the
        # distance) and the cartilage's subsurface bias: within a few mm
        assert np.median(dist) < 2.5 and v.depth_mm.shape == (240, 424)
    with pytest.raises(ValueError, match="femur or tibia"):
        knee_depth_views(femur, tibia, "patella", 1, 0)


def test_color_frames_come_with_their_labels():
    from kneenav_pipeline.sim.knee_views import knee_color_frames

    femur, tibia = procedural_knee(5, "left", "F")
    frames = knee_color_frames(femur, tibia, 5, [0.0, 2.5], Intrinsics.from_hfov(160, 90, 69))
    assert len(frames) == 2
    for rgb, lab in frames:
        assert rgb.shape == (90, 160, 3) and rgb.dtype == np.uint8 and lab.shape == (90, 160)
        assert set(np.unique(lab)) <= {0, 1, 2} and (lab == 1).any() and (lab == 2).any()
        # bone pixels are bright (bone, cartilage), the background is the drape
        assert rgb[lab == 1].mean() > rgb[lab == 0].mean()
