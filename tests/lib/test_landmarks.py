"""Landmark definitions, projection and visibility, rasterization, post-processing and errors."""

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from kneenav_pipeline.lib.camera import Intrinsics
from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.lib.landmarks.definitions import Landmark, load_landmarks, surface_path
from kneenav_pipeline.lib.landmarks.labels import LabelParams, bit_mask, label_frame, landmark_paths
from kneenav_pipeline.lib.landmarks.postprocess import LineFit, fit_line, fit_point, line_errors, surface_point_mm
from kneenav_pipeline.lib.landmarks.projection import LandmarkView, project_landmark, rasterize
from tests.conftest import SHARED_DATA
from tests.sim.conftest import sim_bag  # noqa: F401  (fixture: a tiny simulated session)


def _band(shape, a, b, width):
    m = np.zeros(shape, np.uint8)
    cv2.line(m, a, b, 1, thickness=width)
    return m.astype(float)


# ------------------------------------------------------------------ post-processing, known answers
def test_line_fit_recovers_a_drawn_band_and_ignores_a_smaller_blob():
    prob = _band((120, 160), (20, 30), (140, 90), 5)
    cv2.circle(prob, (20, 100), 4, 1.0, -1)            # a separate blob: not the largest component
    fit = fit_line(prob)
    truth = np.array([140 - 20, 90 - 30], float) / np.hypot(120, 60)
    assert abs(abs(fit.direction @ truth) - 1) < 1e-4
    err, angle = line_errors(np.array([[20.0, 30.0], [140.0, 90.0]]), fit)
    assert err < 0.3 and angle < 0.1
    ends = fit.endpoints[np.argsort(fit.endpoints[:, 0])]                 # the direction's sign is arbitrary
    assert np.linalg.norm(ends - [[20, 30], [140, 90]], axis=1).max() < 4    # within the band's round caps


def test_line_errors_known_answers():
    fit = LineFit.through(np.array([0.0, 10.0]), np.array([100.0, 10.0]))      # y = 10
    err, angle = line_errors(np.array([[0.0, 13.0], [10.0, 7.0]]), fit)
    assert err == pytest.approx(3.0) and angle == pytest.approx(np.degrees(np.arctan2(6, 10)))
    err, angle = line_errors(np.array([[5.0, 14.0], [50.0, 14.0]]), fit)       # parallel, 4 px off
    assert err == pytest.approx(4.0) and angle == pytest.approx(0.0, abs=1e-9)
    # a fit from the two endpoints of a rotated reference: 10 degrees
    c = np.array([50.0, 50.0])
    d = np.array([np.cos(np.radians(10)), np.sin(np.radians(10))])
    _, angle = line_errors(np.stack([c - 30 * d, c + 30 * d]), LineFit.through(c - [30, 0], c + [30, 0]))
    assert angle == pytest.approx(10.0)


def test_a_line_shorter_than_the_minimum_has_no_direction():
    from kneenav_pipeline.lib.landmarks.models import short_line_reason

    ends = np.array([[10.0, 10.0], [13.0, 14.0]])                               # 5 px long
    assert short_line_reason(ends, 5.0) == "" and short_line_reason(ends, 4.9) == ""
    assert short_line_reason(ends, 5.1) == "line 5.0 px long, below min_line_length_px 5.1"
    assert short_line_reason(ends[:1], 100.0) == ""                             # a point is no line
    assert short_line_reason(ends, 0.0) == ""
    # a reference shorter than the minimum keeps its ends' distances but has no angle
    fit = LineFit.through(np.array([0.0, 10.0]), np.array([100.0, 10.0]))      # y = 10
    err, angle = line_errors(np.array([[0.0, 13.0], [3.0, 17.0]]), fit, min_line_px=9.0)   # 5 px long
    assert err == pytest.approx(5.0) and np.isnan(angle)
    assert line_errors(np.array([[0.0, 13.0], [3.0, 17.0]]), fit, min_line_px=5.0)[1] == pytest.approx(
        np.degrees(np.arctan2(4, 3)))


def test_point_centroid_is_probability_weighted_and_misses_are_none():
    prob = np.zeros((80, 80))
    prob[40, 30], prob[40, 32] = 0.6, 1.0                # weighted centroid: u = (0.6*30 + 32) / 1.6
    prob[41, 31] = 0.8
    c = fit_point(prob, threshold=0.5)
    assert c == pytest.approx([(0.6 * 30 + 32 + 0.8 * 31) / 2.4, (0.6 * 40 + 40 + 0.8 * 41) / 2.4])
    assert fit_point(np.full((10, 10), 0.2)) is None and fit_line(np.zeros((10, 10))) is None


def test_surface_point_back_projects_with_the_measured_depth():
    intr = Intrinsics(160, 120, 100.0, 100.0, 80.0, 60.0)
    depth = np.full((120, 160), 400.0, np.float32)
    p = surface_point_mm(np.array([100.0, 60.0]), depth, intr)
    assert p == pytest.approx([20.0 * 400 / 100, 0.0, 400.0])
    assert np.isnan(surface_point_mm(np.array([100.0, 60.0]), np.zeros_like(depth), intr)).all()


# ------------------------------------------------------------------ projection, visibility, raster
def _plane_scene():
    """A 100x100 mm square plate (two triangles) 400 mm in front of the camera, facing it."""
    import trimesh

    v = np.array([[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]], float)
    mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    T = np.eye(4)
    T[2, 3] = 400.0
    intr = Intrinsics(160, 120, 100.0, 100.0, 79.5, 59.5)
    return mesh, T, intr


def test_projection_visibility_needs_bone_label_and_matching_depth():
    mesh, T, intr = _plane_scene()
    line = Landmark("femur", "whitesides_line", "line", np.array([[-30.0, 0, 0], [30.0, 0, 0]]))
    path = surface_path(line, mesh, step_mm=1.0)
    assert len(path) == 61 and np.abs(path[:, 2]).max() < 1e-4        # on the surface
    depth = np.full((120, 160), 400.0, np.float32)
    bone = np.ones((120, 160), bool)
    view = project_landmark(path, "line", T, intr, bone, depth)
    assert view.visible and view.seen.all()
    np.testing.assert_allclose(view.endpoints_px, [[79.5 - 7.5, 59.5], [79.5 + 7.5, 59.5]])
    # tissue 30 mm in front of the middle third: the depth test hides that stretch
    depth[:, 75:85] = 370.0
    view = project_landmark(path, "line", T, intr, bone, depth)
    assert 0 < view.seen.sum() < len(path) and not view.seen[30]
    band = rasterize(view, (120, 160), band_width_px=3, disc_radius_px=2)
    assert band[59, 73] and not band[59, 80]                             # the occluded stretch is a gap
    # not labelled as bone: not visible at all
    assert not project_landmark(path, "line", T, intr, np.zeros_like(bone), None).visible
    # behind the camera or outside the image: not visible
    T_back = T.copy()
    T_back[2, 3] = -400.0
    assert not project_landmark(path, "line", T_back, intr, None, None).visible


def test_the_pose_depth_offset_is_taken_out_and_the_mesh_hides_what_is_behind_it():
    """A pose 12 mm too far (a marker's weak axis) fails the raw 5 mm depth test; with the
    plate's mesh the offset is measured on the labelled pixels (12 mm) and taken out. A second
    plate 20 mm in front of the first hides a landmark on the back one, whatever the depth says."""
    import trimesh

    from kneenav_pipeline.lib.landmarks.projection import pose_depth_offset_mm
    from kneenav_pipeline.lib.registration.model import mesh_raycaster

    mesh, T, intr = _plane_scene()
    line = Landmark("femur", "whitesides_line", "line", np.array([[-30.0, 0, 0], [30.0, 0, 0]]))
    path = surface_path(line, mesh, step_mm=1.0)
    depth = np.full((120, 160), 400.0, np.float32)
    bone = np.zeros((120, 160), bool)
    bone[40:80, 50:110] = True
    T_far = T.copy()
    T_far[2, 3] = 412.0
    assert not project_landmark(path, "line", T_far, intr, bone, depth).visible
    rc = mesh_raycaster(mesh.vertices, mesh.faces)
    offset = pose_depth_offset_mm(rc, T_far, intr, bone, depth)
    assert offset == pytest.approx(-12.0, abs=1e-3)
    view = project_landmark(path, "line", T_far, intr, bone, depth, raycaster=rc, depth_offset_mm=offset)
    assert view.visible and view.seen.all()
    assert np.isnan(pose_depth_offset_mm(rc, T_far, intr, np.zeros_like(bone), depth))     # nothing to measure
    # the same landmark on the back of a two-plate bone: the front plate's surface is hit first
    front = mesh.vertices + [0.0, 0.0, -20.0]
    two = trimesh.Trimesh(np.vstack([mesh.vertices, front]), [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], process=False)
    hidden = project_landmark(path, "line", T, intr, bone, None, raycaster=mesh_raycaster(two.vertices, two.faces))
    assert not hidden.visible


def test_the_depth_search_finds_the_agreeing_depth_beside_an_in_plane_pose_error():
    """A point 400 mm away behind a band of 370 mm tissue (columns 50-83): its own pixel (column
    80) fails the 5 mm test. The 5x5 window median reads 400 from column 84 on, 4 px away: a search
    of 16 mm on the bone (fx 100 px at 400 mm: 4 px) reaches it, 8 mm (2 px) does not."""
    from kneenav_pipeline.lib.landmarks.projection import nearest_depth_residual_mm

    depth = np.full((120, 160), 400.0, np.float32)
    depth[:, 50:84] = 370.0
    uv = np.array([[80.0, 60.0], [80.0, 60.0], [80.0, 60.0], [20.0, 60.0]])
    r = nearest_depth_residual_mm(depth, uv, np.array([400.0, 400.0, 400.0, 390.0]), np.array([0.0, 2.0, 4.0, 0.0]))
    np.testing.assert_allclose(r, [30.0, 30.0, 0.0, 10.0])
    assert np.isnan(nearest_depth_residual_mm(np.zeros_like(depth), uv[:1], np.array([400.0]), np.array([4.0])))[0]

    mesh, T, intr = _plane_scene()
    point = Landmark("femur", "knee_center", "point", np.array([[0.5, 0.0, 0.0]]))    # u = 79.5 + 0.125
    path = surface_path(point, mesh, step_mm=1.0)
    bone = np.ones((120, 160), bool)
    assert not project_landmark(path, "point", T, intr, bone, depth).visible
    assert not project_landmark(path, "point", T, intr, bone, depth, depth_search_mm=8.0).visible
    assert project_landmark(path, "point", T, intr, bone, depth, depth_search_mm=16.0).visible


def test_label_frame_bits_round_trip_through_a_16_bit_png(tmp_path):
    from PIL import Image

    from kneenav_pipeline.lib.segmentation.stages import write_mask_png

    mesh, T, intr = _plane_scene()
    lms = [Landmark("femur", "knee_centre", "point", np.array([[0.0, 0.0, 0.0]])),
           Landmark("femur", "whitesides_line", "line", np.array([[-30.0, 24, 0], [30.0, 24, 0]])),
           Landmark("tibia", "knee_centre", "point", np.array([[20.0, -20.0, 0.0]]))]
    paths = landmark_paths(lms, {"femur": mesh, "tibia": mesh}, 1.0)
    labels = np.ones((120, 160), np.uint8)             # all femur: the tibia landmark is not on its bone
    bits, views = label_frame(lms, paths, {"femur": T, "tibia": T}, labels, None, intr,
                              LabelParams(band_width_px=3, disc_radius_px=2))
    write_mask_png(tmp_path / "bits.png", bits)
    back = np.asarray(Image.open(tmp_path / "bits.png"))
    assert back.dtype == np.uint16 and (back == bits).all()
    assert bit_mask(back, 0)[60, 80] == 1 and bit_mask(back, 0).sum() == 13         # disc of radius 2
    assert bit_mask(back, 1)[65, 80] == 1 and bit_mask(back, 1)[60, 80] == 0      # v = 59.5 + 6 px
    assert bit_mask(back, 2).sum() == 0 and not views[2][1].visible


def test_landmark_file_errors_name_the_field(tmp_path):
    good = {"format": "kneenav-landmarks/1", "units": "mm",
            "femur": {"points": {"knee_centre": [0, 0, 0]}, "lines": {"whitesides_line": [[0, 0, 0], [0, 30, 5]]}}}
    (tmp_path / "ok.json").write_text(json.dumps(good))
    lms = load_landmarks(tmp_path / "ok.json")
    assert [(lm.key, lm.kind) for lm in lms] == [("femur/knee_centre", "point"), ("femur/whitesides_line", "line")]
    cases = [({**good, "units": "m"}, "field 'units'"),
             ({**good, "format": "x"}, "field 'format'"),
             ({**good, "femur": {"points": {"knee_centre": [0, 0]}}}, "femur.points.knee_centre"),
             ({**good, "femur": {"lines": {"whitesides_line": [[0, 0, 0], [0, 0, 0.5]]}}}, "under 1 mm"),
             ({**good, "femur": {"points": {"knee_centre": [0.01, 0.02, float("nan")]}}}, "finite"),
             ({"format": "kneenav-landmarks/1", "units": "mm"}, "defines no")]
    for k, (data, expected) in enumerate(cases):
        (tmp_path / f"bad{k}.json").write_text(json.dumps(data))
        with pytest.raises(InputError, match=expected):
            load_landmarks(tmp_path / f"bad{k}.json")
    (tmp_path / "far.json").write_text(json.dumps({**good, "femur": {"points": {"knee_centre": [900, 0, 0]}}}))
    with pytest.raises(InputError, match="wrong units or frame"):
        load_landmarks(tmp_path / "far.json", {"femur": 120.0})
    with pytest.raises(InputError, match="does not exist"):
        load_landmarks(tmp_path / "missing.json")


# ------------------------------------------------------------------ against the simulator
def test_projection_and_visibility_agree_with_the_simulator(sim_bag):
    """The simulator's own landmark table (true pose, renderer's visibility) against our
    projection with the true pose, the true bone mask and the recording's measured depth."""
    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.landmarks.stages import session_landmarks, simulator_truth
    from kneenav_pipeline.lib.pointcloud import align_depth_to_color
    from kneenav_pipeline.lib.recording import open_recording

    root, row = sim_bag
    layout = DataLayout(root)
    _, landmarks, meshes = session_landmarks(layout, row["session"])
    paths = landmark_paths(landmarks, meshes, 1.0)
    truth = simulator_truth(layout, row["session"])
    sim = pd.read_parquet(layout.sim_ground_truth_dir(row["session"]) / "landmarks.parquet")
    agree, total, checked, differ = 0, 0, 0, {}
    # the simulated camera's true calibration (the recording stores the nominal one): the same
    # projection as the simulator's ground truth
    import json

    from kneenav_pipeline.lib.camera import Intrinsics

    true = json.loads((layout.sim_ground_truth_dir(row["session"]) / "camera.json").read_text())["true_calibration"]
    color = Intrinsics(**{**true["color"], "coeffs": tuple(true["color"]["coeffs"])})
    T_color_depth = np.array(true["T_color_depth"])
    with open_recording(row["recording"]) as rec:
        for frame in rec.iter_depth():
            depth = align_depth_to_color(frame.pixels, rec.depth_scale_m, rec.depth, color, T_color_depth)
            poses, mask_path = truth[frame.frame_number]
            mask = cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)
            _, views = label_frame(landmarks, paths, poses, mask, depth, color, LabelParams())
            for lm, view in views:
                if lm.kind != "point":
                    continue
                s = sim[(sim["frame_number"] == frame.frame_number) & (sim["bone"] == lm.bone)
                        & (sim["landmark"] == lm.name)].iloc[0]
                assert view.uv_px[0] == pytest.approx([s.u_px, s.v_px], abs=0.02)     # same projection
                agree += int(view.visible == bool(s.visible))
                if view.visible != bool(s.visible):
                    differ[f"{lm.key} sim {'seen' if s.visible else 'hidden'}"] = \
                        differ.get(f"{lm.key} sim {'seen' if s.visible else 'hidden'}", 0) + 1
                total += 1
                checked += int(bool(s.visible))
    assert total > 50 and checked > 5
    # where the two differ, the simulator sees the landmark and the measured depth does not
    # confirm it (the medial epicondyle seen obliquely through the gutter, condyles at grazing
    # angles: the D435 model returns no depth or an edge's there); a label never claims a
    # landmark the renderer hides (0.88 agreement on this session, 2026-12-15; 0.81 since the gap
    # station and the wider proximal window, 2026-12-21: the anterior cortex seen over the window's
    # rim at grazing angles, where the sensor gives an edge's depth)
    assert not any(k.endswith("sim hidden") for k in differ), differ
    assert agree / total >= 0.78, f"visibility agrees on {agree}/{total}; differs: {differ}"


def test_geometric_method_against_the_simulators_own_landmark_table(sim_bag):
    """predict_session's geometric route scored against the simulator's landmark table (written
    by the simulator's renderer, not by this code): with the true poses every visible point is
    found within 0.05 px; with poses 2 mm off along the camera's x axis each point misses by
    fx 2 / z px (its depth z), as a pinhole predicts."""
    from kneenav_pipeline.lib.camera import make_T, transform_points
    from kneenav_pipeline.lib.landmarks.evaluation import predict_session
    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.landmarks.stages import session_landmarks, simulator_truth

    root, row = sim_bag
    layout = DataLayout(root)
    gt_dir = layout.sim_ground_truth_dir(row["session"])
    _, landmarks, _ = session_landmarks(layout, row["session"])
    truth = simulator_truth(layout, row["session"])
    sim = pd.read_parquet(gt_dir / "landmarks.parquet")
    true = json.loads((gt_dir / "camera.json").read_text())["true_calibration"]
    intr = Intrinsics(**{**true["color"], "coeffs": tuple(true["color"]["coeffs"])})
    points = {lm.key: lm for lm in landmarks if lm.kind == "point"}
    rgb_path = root / "frame.png"
    cv2.imwrite(str(rgb_path), np.zeros((intr.height, intr.width, 3), np.uint8))
    frames = sorted(truth)[:6]
    rows, images, depth_of = [], {}, {}
    for n in frames:
        poses = truth[n][0]
        for s_row in sim[(sim["frame_number"] == n) & sim["visible"]].itertuples(index=False):
            key = f"{s_row.bone}/{s_row.landmark}"
            if key not in points:
                continue
            z = transform_points(poses[s_row.bone], points[key].points_mm)[0, 2]
            depth_of[(n, key)] = z
            rows.append({"frame_index": n, "bone": s_row.bone, "landmark": s_row.landmark, "kind": "point",
                         "truth_visible": True, "truth_u0": s_row.u_px, "truth_v0": s_row.v_px,
                         "truth_u1": s_row.u_px, "truth_v1": s_row.v_px, "truth_z0_mm": z, "truth_z1_mm": z,
                         "truth_x_mm": np.nan, "truth_y_mm": np.nan, "truth_z_mm": np.nan,
                         "truth_T_cam_model": poses[s_row.bone].ravel().tolist()})
        images[n] = rgb_path
    assert len(rows) >= 6
    shift = make_T(t=[2.0, 0.0, 0.0])
    for offset in (np.eye(4), shift):
        regs = [{"frame_index": n, "bone": b, "success": True, "T_cam_model": (offset @ truth[n][0][b]).ravel().tolist()}
                for n in frames for b in ("femur", "tibia")]
        table, _ = predict_session(labels_table=pd.DataFrame(rows), landmarks=landmarks, images=images,
                                   depth_of=lambda i: None, models=None, registrations=pd.DataFrame(regs), intr=intr)
        # without a network the fused route is the geometric one
        fused = table[table["method"] == "fused"]
        assert set(table["method"]) == {"geometric", "fused"} and (fused["source"] == "geometric").all()
        table = table[table["method"] == "geometric"]
        np.testing.assert_allclose(fused["err_px"].to_numpy(), table["err_px"].to_numpy())
        scored = table[table["reference_visible"] & (table["kind"] == "point")]
        assert len(scored) == len(rows) and scored["detected"].all()
        if offset is shift:
            expected = np.array([intr.fx * 2.0 / depth_of[(int(r.frame_index), f"{r.bone}/{r.landmark}")]
                                 for r in scored.itertuples(index=False)])
            np.testing.assert_allclose(scored["err_px"].to_numpy(), expected, rtol=0.03)
        else:
            assert scored["err_px"].max() < 0.05


@pytest.mark.skipif(not (SHARED_DATA / "bones").is_dir(), reason="../shared/data/bones is absent")
def test_second_observer_rows_from_a_multi_rater_landmark_file(tmp_path):
    """The VSD femur's 5 raters: one rater<k> row per rater and visible point landmark, its 3D
    error the distance of that rater's mean pick to the consensus (a few mm, as the data says)."""
    from kneenav_pipeline.lib.landmarks.evaluation import predict_session, summarize_predictions
    from kneenav_pipeline.sim.bones import load_real_bone

    vsd = SHARED_DATA / "bones" / "vsd_z013"
    femur = load_real_bone(vsd / "Femur_L.ply", "femur", "left", landmarks_file=vsd / "femur_landmarks_5raters.json")
    (tmp_path / "lm.json").write_text(json.dumps({"format": "kneenav-landmarks/1", "units": "mm",
                                                  "femur": femur.landmarks_json()}))
    landmarks = load_landmarks(tmp_path / "lm.json")
    assert sum(len(lm.raters) > 0 for lm in landmarks) == 7
    # an anterior view: anatomical +y (anterior) toward the camera, superior up, 400 mm away
    R_cam_anat = np.array([[-1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]])
    T_cam_anat = np.eye(4)
    T_cam_anat[:3, :3], T_cam_anat[2, 3] = R_cam_anat, 400.0
    T = T_cam_anat @ femur.T_anat_model
    intr = Intrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    paths = landmark_paths(landmarks, {"femur": femur.trimesh()}, 1.0)
    _, views = label_frame(landmarks, paths, {"femur": T}, None, None, intr, LabelParams())
    rows = []
    for lm, v in views:
        e = v.endpoints_px
        p3 = T[:3, :3] @ lm.points_mm[0] + T[:3, 3]
        rows.append({"frame_index": 0, "bone": "femur", "landmark": lm.name, "kind": lm.kind, "truth_visible": v.visible,
                     "truth_u0": e[0, 0], "truth_v0": e[0, 1], "truth_u1": e[-1, 0], "truth_v1": e[-1, 1],
                     "truth_z0_mm": p3[2], "truth_z1_mm": p3[2], "truth_x_mm": p3[0], "truth_y_mm": p3[1],
                     "truth_z_mm": p3[2], "truth_T_cam_model": T.ravel().tolist()})
    cv2.imwrite(str(tmp_path / "f.png"), np.zeros((480, 640, 3), np.uint8))
    regs = pd.DataFrame(columns=["frame_index", "bone", "success", "T_cam_model"]).astype({"success": bool})
    table, _ = predict_session(labels_table=pd.DataFrame(rows), landmarks=landmarks, images={0: tmp_path / "f.png"},
                               depth_of=lambda i: None, models=None, registrations=regs, intr=intr)
    raters = table[table["method"].str.startswith("rater")]
    assert set(raters["method"]) == {f"rater{k}" for k in range(1, 6)}
    assert len(raters) == 7 * 5 and raters["detected"].all()
    spread = raters.groupby("landmark")["err_mm"].median()
    assert (spread > 0.2).all() and (spread < 15).all()          # a few mm between observers
    # err_px is the projected distance at 400 mm: about err_mm * 600 / 400 for a frontal offset
    assert (raters["err_px"] <= raters["err_mm"] * 600 / 380 + 1e-6).all()
    geo = table[table["method"] == "geometric"]
    assert not geo["detected"].any() and (geo["reason"] == "no successful registration in this frame").all()
    assert (summarize_predictions(table).query("method == 'geometric'")["failures"] > 0).all()
