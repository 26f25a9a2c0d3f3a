"""The simulated surgeon's camera path: every session visits every station, and the views show
the landmarks a TKA navigates by (on bone, passing the depth test)."""

import numpy as np
import pytest

from kneenav_pipeline.lib.camera import Intrinsics, invert_T
from kneenav_pipeline.lib.landmarks.definitions import Landmark, surface_path
from kneenav_pipeline.lib.landmarks.projection import project_landmark
from kneenav_pipeline.sim.bones import procedural_knee
from kneenav_pipeline.sim.camera_path import DEFAULT_STATIONS, station_weights
from kneenav_pipeline.sim.knee_views import knee_scene
from kneenav_pipeline.sim.render import FrameRenderer, labels_from_hits


@pytest.mark.parametrize("seconds", [2.0, 10.0, 60.0])
def test_every_session_of_two_seconds_or_more_visits_every_station(seconds):
    for offset in (0.0, 1.7, 3.9):
        seen = set()
        for t in np.linspace(0, seconds, 200, endpoint=False):
            w = station_weights(float(t), seconds, DEFAULT_STATIONS, offset)
            assert np.isclose(sum(w.values()), 1.0) and min(w.values()) >= 0.0
            seen.add(max(w, key=w.get))
        assert seen == set(DEFAULT_STATIONS)
    assert station_weights(3.0, 10.0, ["anterior"], 0.5) == {"anterior": 1.0}
    # a 1 s session: the stations' minimum dwell (0.3 s) leaves no time for all five
    assert len({max(w, key=w.get) for w in (station_weights(float(t), 1.0, DEFAULT_STATIONS, 0.0)
                                             for t in np.linspace(0, 1.0, 50, endpoint=False))}) < len(DEFAULT_STATIONS)


def test_dwell_shares_follow_the_stations_weights():
    # a 10 s session: each station's share of the time is its dwell over the sum of the dwells
    from kneenav_pipeline.sim.camera_path import STATIONS

    ts = np.linspace(0, 10.0, 2000, endpoint=False)
    held = [max(w, key=w.get) for w in (station_weights(float(t), 10.0, DEFAULT_STATIONS, 0.0) for t in ts)]
    dwell = [STATIONS[s].dwell for s in DEFAULT_STATIONS]
    for k, name in enumerate(DEFAULT_STATIONS):
        # the blend hands over at the smoothstep's middle: a station is the nearest from the last
        # quarter of the previous one's dwell to three quarters into its own
        expected = (0.25 * dwell[k - 1] + 0.75 * dwell[k]) / sum(dwell)
        assert abs(held.count(name) / len(ts) - expected) < 0.01, name


def test_the_views_show_the_landmarks():
    """Share of frames (4 subjects x 20 times of a 10 s session, 320x180) in which each landmark
    lies on visible bone: the epicondyles through the gutters, the plateau in the distal view, the
    posterior condyles through the distracted flexion gap (the ``gap`` station); aim 0.2 each."""
    intr = Intrinsics.from_hfov(320, 180, 69)
    shown, frames = {}, 0
    for seed, side in [(1, "left"), (2, "right"), (3, "left"), (4, "right")]:
        femur, tibia = procedural_knee(seed, side, "M")
        scene = knee_scene(femur, tibia, seed, seconds=10.0)
        paths = {}
        for bone, model in (("femur", femur), ("tibia", tibia)):
            for name, p in model.landmarks.items():
                p = np.atleast_2d(p)
                kind = "line" if len(p) == 2 else "point"
                paths[(bone, name)] = (kind, surface_path(Landmark(bone, name, kind, p), model, 2.0))
        renderer = FrameRenderer(scene)
        for t in np.linspace(0, 10.0, 20, endpoint=False):
            rc, active = renderer.build(float(t))
            T_world_cam = scene.T_world_cam(float(t))
            hits = renderer.cast(rc, intr, T_world_cam)
            labels = labels_from_hits(hits.obj, active)
            z = np.where(np.isfinite(hits.z_mm), hits.z_mm, 0.0)
            frames += 1
            for (bone, name), (kind, path) in paths.items():
                T = invert_T(T_world_cam) @ scene.T_world_bone_model(bone, float(t))
                view = project_landmark(path, kind, T, intr, labels == (1 if bone == "femur" else 2), z, 5.0)
                shown[(bone, name)] = shown.get((bone, name), 0) + int(view.visible)
    share = {k: v / frames for k, v in shown.items()}
    assert len(share) == 13 and min(share.values()) >= 0.15, share
    assert np.median(list(share.values())) >= 0.25, share
    for k in (("femur", "medial_epicondyle"), ("femur", "lateral_epicondyle"), ("femur", "posterior_medial_condyle"),
              ("femur", "posterior_lateral_condyle"), ("femur", "anterior_cortex"), ("tibia", "lateral_plateau"),
              ("tibia", "knee_centre")):
        assert share[k] >= 0.2, (k, share)
