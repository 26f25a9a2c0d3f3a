"""Marker poses against the simulator's ground truth, the pose math on an exact synthetic marker,
and inpainting that leaves no marker behind."""

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from kneenav_pipeline.lib.camera import Intrinsics, make_T, rotation_error_deg, transform_points
from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.lib.inpaint import inpaint, marker_mask
from kneenav_pipeline.lib.markers import (detect_marker_ids, detect_markers, make_detector, marker_object_points,
                                          plate_polygon_px)
from kneenav_pipeline.lib.recording import open_recording
from kneenav_pipeline.sim.scene import aruco_plate_texture
from tests.sim.conftest import sim_markers  # noqa: F401


def _render_plate(intr: Intrinsics, T_cam_marker: np.ndarray, marker_id: int, size_mm: float, supersample=4):
    """An anti-aliased image of a marker plate (1.5 x size) on grey, by a supersampled homography."""
    tex = aruco_plate_texture("DICT_4X4_50", marker_id, px=240)
    S, plate = tex.shape[0], 1.5 * size_mm
    # texture pixel (u, v) -> marker plane (x, y): centres of texels span the plate
    A = np.array([[plate / S, 0, -plate / 2 + plate / S / 2], [0, -plate / S, plate / 2 - plate / S / 2], [0, 0, 1]])
    K = intr.K.copy()
    K[:2] *= supersample
    K[0, 2] += (supersample - 1) / 2      # pixel centres: big (i*s + (s-1)/2) is small i
    K[1, 2] += (supersample - 1) / 2
    H = K @ T_cam_marker[:3, [0, 1, 3]] @ A
    big = cv2.warpPerspective(tex, H, (intr.width * supersample, intr.height * supersample), flags=cv2.INTER_LINEAR,
                              borderValue=110)
    small = cv2.resize(big, (intr.width, intr.height), interpolation=cv2.INTER_AREA)
    return np.repeat(small[..., None], 3, axis=2)


def test_pose_of_an_exact_marker_is_within_1_5_deg_and_2_5_mm():
    intr = Intrinsics.from_hfov(640, 480, 60)
    rng = np.random.default_rng(3)
    detector = make_detector("DICT_4X4_50")
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        # facing the camera (marker z toward it) then tilted 10-35 degrees
        R = cv2.Rodrigues(axis * np.radians(rng.uniform(10, 35)))[0] @ np.diag([1.0, -1.0, -1.0])
        T = make_T(R, [rng.uniform(-30, 30), rng.uniform(-20, 20), rng.uniform(250, 350)])
        dets = detect_markers(_render_plate(intr, T, 7, 30.0), intr, 30.0, detector)
        assert [d.marker_id for d in dets] == [7]
        d = dets[0]
        assert rotation_error_deg(d.T_cam_marker, T) < 1.5
        assert np.linalg.norm(d.T_cam_marker[:3, 3] - T[:3, 3]) < 2.5
        assert d.reprojection_px < 0.3 and 0 < d.ambiguity < 1


def test_undistort_inverts_the_forward_model():
    intr = Intrinsics(640, 480, 600, 600, 320, 240, "Brown Conrady", (0.12, -0.25, 0.001, -0.0015, 0.08))
    pts = np.random.default_rng(0).uniform([-150, -100, 400], [150, 100, 600], size=(50, 3))
    ideal = Intrinsics(640, 480, 600, 600, 320, 240).project(pts)
    np.testing.assert_allclose(intr.undistort_pixels(intr.project(pts)), ideal, atol=1e-6)


def test_unknown_dictionary_is_a_clear_error():
    with pytest.raises(InputError, match="unknown ArUco dictionary 'DICT_9X9'"):
        make_detector("DICT_9X9")


def _gt(root, session):
    gt = root / "sim" / session / "ground_truth"
    cam = json.loads((gt / "camera.json").read_text())
    return cam, pd.read_parquet(gt / "markers.parquet"), gt


def test_marker_poses_match_simulator_ground_truth(sim_markers):
    root, row = sim_markers
    cam, gt, _ = _gt(root, row["session"])
    detector = make_detector("DICT_4X4_50")
    rot, trans, seen = [], [], 0
    with open_recording(row["recording"]) as rec:
        for f in rec.iter_color():
            for d in detect_markers(f.pixels, rec.color, cam["scene_params"]["marker_size_mm"], detector):
                g = gt[(gt.frame_number == f.frame_number) & (gt.marker_id == d.marker_id)]
                assert len(g) == 1                        # never a marker id the scene does not have
                T = np.asarray(g.T_cam_marker.iloc[0]).reshape(4, 4)
                rot.append(rotation_error_deg(T, d.T_cam_marker))
                trans.append(np.linalg.norm(T[:3, 3] - d.T_cam_marker[:3, 3]))
            seen += 1
    print(f"marker poses vs ground truth: {len(rot)} detections in {seen} frames, median rotation "
          f"{np.median(rot):.2f} deg, translation {np.median(trans):.2f} mm")
    assert len(rot) >= seen                              # two markers in most frames
    # small (25 px) planar markers: rotation is the weak part of a square-marker pose
    assert np.median(rot) < 8.0 and np.median(trans) < 4.0


def test_inpainting_removes_every_marker_and_keeps_the_bones(sim_markers):
    root, row = sim_markers
    cam, gt, gt_dir = _gt(root, row["session"])
    size = cam["scene_params"]["marker_size_mm"]
    detector = make_detector("DICT_4X4_50")
    checked = 0
    with open_recording(row["recording"]) as rec:
        for f in rec.iter_color():
            if f.frame_number % 3:
                continue
            dets = detect_markers(f.pixels, rec.color, size, detector)
            if not dets:
                continue
            mask = marker_mask(f.pixels, dets, rec.color, size)
            out = inpaint(f.pixels, mask)
            assert detect_marker_ids(out, detector) == []
            # the ground-truth plate is inside the mask
            for d in dets:
                g = gt[(gt.frame_number == f.frame_number) & (gt.marker_id == d.marker_id)]
                T = np.asarray(g.T_cam_marker.iloc[0]).reshape(4, 4)
                plate = rec.color.project(transform_points(T, marker_object_points(1.5 * size)))
                gt_plate = np.zeros(mask.shape, np.uint8)
                cv2.fillConvexPoly(gt_plate, np.round(plate).astype(np.int32), 1)
                assert mask[gt_plate > 0].mean() > 0.98
            # few bone pixels are touched: the window over the anterior cortex shows bone around the
            # femoral pin, and the mask's margin reaches it (3.8 % in one frame, 2026-12-15)
            bones = cv2.imread(str(gt_dir / "masks" / f"{f.frame_number:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            assert (mask & bones).sum() <= 0.05 * bones.sum()
            assert np.array_equal(out[~mask], f.pixels[~mask])
            checked += 1
    assert checked >= 3
    blank = np.full((40, 60, 3), 90, np.uint8)
    assert not marker_mask(blank, [], Intrinsics.from_hfov(60, 40, 60), size).any()


@pytest.mark.parametrize("method", ["telea", "ns"])
def test_inpainting_in_the_masks_box_gives_the_whole_frames_result(method):
    """cv2.inpaint on the mask's box (grown by the radius) is cv2.inpaint on the whole frame:
    the same pixels, for two markers apart, one at the image's edge."""
    rng = np.random.default_rng(3)
    rgb = cv2.GaussianBlur(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8), (7, 7), 2.0)
    mask = np.zeros((240, 320), np.uint8)
    cv2.circle(mask, (80, 60), 14, 1, -1)
    cv2.rectangle(mask, (290, 200), (319, 239), 1, -1)
    flag = cv2.INPAINT_TELEA if method == "telea" else cv2.INPAINT_NS
    np.testing.assert_array_equal(inpaint(rgb, mask > 0, method=method, radius_px=5), cv2.inpaint(rgb, mask, 5, flag))


def test_plate_polygon_is_the_scaled_marker_square():
    intr = Intrinsics.from_hfov(640, 480, 60)
    T = make_T(np.diag([1.0, -1.0, -1.0]), [0, 0, 300])
    det = detect_markers(_render_plate(intr, T, 3, 30.0), intr, 30.0, make_detector("DICT_4X4_50"))[0]
    plate = plate_polygon_px(det, intr, 45.0)
    side = np.linalg.norm(plate[1] - plate[0])
    assert side == pytest.approx(45.0 * intr.fx / 300, rel=0.02)



def test_per_frame_steps_give_the_serial_result_on_threads(sim_markers, tmp_path, monkeypatch):
    """marker_pose_table, inpaint_frames and marker_ids_in_frames on 3 threads: the same tables and
    byte-identical images as on 1 (each frame's work depends only on that frame)."""
    from kneenav_pipeline.lib.frames import extract_frames
    from kneenav_pipeline.lib.inpaint import inpaint_frames
    from kneenav_pipeline.lib.markers import marker_ids_in_frames, marker_pose_table

    root, row = sim_markers
    cam, _, _ = _gt(root, row["session"])
    size = cam["scene_params"]["marker_size_mm"]
    with open_recording(row["recording"]) as rec:
        frames = extract_frames(rec, tmp_path / "frames", fps=10)
        intr = rec.color
    runs = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("OMP_NUM_THREADS", threads)
        poses = marker_pose_table(tmp_path / "frames", frames, intr, dictionary="DICT_4X4_50", size_mm=size,
                                  bone_of_id={0: "femur", 1: "tibia"}, max_reprojection_px=2.0)
        out = tmp_path / f"inpainted_{threads}"
        table = inpaint_frames(tmp_path / "frames", frames, poses, intr, out)
        runs[threads] = (poses, table, out)
    (p1, t1, o1), (p3, t3, o3) = runs["1"], runs["3"]
    assert len(p1) >= len(frames) and p1["accepted"].any()       # markers in most frames
    pd.testing.assert_frame_equal(p1, p3)
    pd.testing.assert_frame_equal(t1, t3)
    for name in t1["path"]:
        assert (o1 / name).read_bytes() == (o3 / name).read_bytes()
    found = marker_ids_in_frames([tmp_path / "frames" / p for p in frames["color_path"]], "DICT_4X4_50")
    assert sum(bool(ids) for ids in found) >= len(frames) // 2
    assert marker_ids_in_frames([o3 / name for name in t3["path"]], "DICT_4X4_50") == [[]] * len(t3)
    (o3 / t3["path"].iloc[0]).write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot be read as an image"):
        marker_ids_in_frames([o3 / name for name in t3["path"]], "DICT_4X4_50")
