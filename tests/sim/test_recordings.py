"""The simulator's recordings play back in the real readers and agree with the ground truth."""

import hashlib
import json
import struct
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.recordings import playback
from tests.sim.conftest import tiny_params


def _gt(root: Path, session: str):
    gt = root / "sim" / session / "ground_truth"
    return json.loads((gt / "camera.json").read_text()), pd.read_parquet(gt / "frames.parquet"), gt


@pytest.mark.parametrize("which", ["sim_bag", "sim_db3_trailer"])
def test_pyrealsense2_plays_the_recording(which, request):
    root, row = request.getfixturevalue(which)
    cam, frames, _ = _gt(root, row["session"])
    pb = playback(Path(row["recording"]))
    n = len(frames)
    assert pb["depth_scale"] == pytest.approx(0.001, rel=1e-6)
    assert (pb["depth_intr"].width, pb["depth_intr"].height) == (cam["depth"]["width"], cam["depth"]["height"])
    assert (pb["color_intr"].width, pb["color_intr"].height) == (cam["color"]["width"], cam["color"]["height"])
    assert pb["color_intr"].fx == pytest.approx(cam["color"]["fx"], rel=1e-5)
    assert pb["depth_intr"].ppy == pytest.approx(cam["depth"]["ppy"], rel=1e-5)
    assert pb["fps"] == cam["fps"]
    np.testing.assert_allclose(pb["t_depth_to_color_m"], np.array(cam["T_color_depth"])[:3, 3] / 1000, atol=1e-6)
    # librealsense may hold back the first frame of a stream; every number is in range
    assert len(pb["depth_frames"]) >= n - 2 and max(pb["depth_frames"]) == n - 1
    assert len(pb["color_frames"]) >= n - 2
    # depth against the ground truth: the femur surface seen by the depth camera, pooled over the
    # frames (the D435 model's noise is a smooth field per frame: one frame's femur patch spans a
    # few correlation lengths, so it is pooled over frames to have many independent draws)
    z_scores = np.concatenate([_femur_depth_residual(root, row["session"], k, pb["depth_images"][k].astype(float))
                               for k in sorted(pb["depth_images"])])
    # Gaussian: median |r| / sigma = 0.67 (tissue in front of the bone within 4 sigma, cartilage's
    # 0.5 mm and 8 ms of camera motion add a little)
    assert 0.45 < np.median(np.abs(z_scores)) < 1.0


def _femur_depth_residual(root, session, frame_number, depth_raw):
    """(measured depth - ray-cast z of the posed pre-op femur) / sigma_z, where the femur is seen."""
    import open3d as o3d
    import trimesh

    from kneenav_pipeline.lib.camera import Intrinsics, invert_T

    cam, frames, _ = _gt(root, session)
    intr = Intrinsics(**{**cam["depth"], "coeffs": tuple(cam["depth"]["coeffs"])})
    T_cam_femur = np.array(frames.set_index("frame_number").loc[frame_number, "T_cam_femur"]).reshape(4, 4)
    # the camera's true calibration (the recording stores the nominal one)
    T_depth_femur = invert_T(np.array(cam["true_calibration"]["T_color_depth"])) @ T_cam_femur
    mesh = trimesh.load(root / "preop" / "sub01" / "femur.ply", force="mesh")
    v = np.asarray(mesh.vertices) @ T_depth_femur[:3, :3].T + T_depth_femur[:3, 3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    rays = np.concatenate([np.zeros(intr.pixel_rays().shape), intr.pixel_rays()], -1).astype(np.float32)
    z = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    from kneenav_pipeline.params import SensorParams
    from kneenav_pipeline.sim.sensor import D435

    sensor = D435.from_params(SensorParams(**cam["sensor_params"]))
    sigma = sensor.depth_sigma_mm(z)
    seen = np.isfinite(z) & (depth_raw > 0)
    # the camera's own scale bias and flatness error, drawn again from its device seed
    device = sensor.device(cam["device_seed"])
    z_dev = np.where(seen, z, 0.0) * device.depth_scale_factor + device.flatness_mm(np.where(seen, z, 0.0), intr)
    r = (depth_raw[seen] - z_dev[seen]) / sigma[seen]
    visible = np.abs(r) < 4.0          # the rest is occluded by tissue or tools, or a flying pixel
    return r[visible]


def test_rosbags_reads_both_formats_and_the_sdk_trailer(sim_bag, sim_db3_trailer):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    for (root, row), store in ((sim_bag, Stores.ROS1_NOETIC), (sim_db3_trailer, Stores.ROS2_HUMBLE)):
        path = Path(row["recording"])
        with AnyReader([path], default_typestore=get_typestore(store)) as reader:
            topics = {c.topic: c for c in reader.connections}
            depth_topics = [t for t in topics if "Depth_0/image/data" in t]
            assert depth_topics, sorted(topics)
            conns = [topics[depth_topics[0]]]
            n = 0
            for conn, _, raw in reader.messages(connections=conns):
                if path.suffix == ".bag":
                    msg = reader.deserialize(raw, conn.msgtype)
                else:
                    msg = reader.deserialize(raw, conn.msgtype)
                assert msg.encoding in ("mono16", "16UC1") or "compressed" in str(getattr(msg, "format", ""))
                n += 1
            assert n >= row["frames"] - 1


def test_sdk_trailer_bag_has_depth_units_after_data(tmp_path):
    from rosbags.highlevel import AnyReader

    from kneenav_pipeline.sim.cohort import simulate_cohort

    rows = simulate_cohort(tmp_path, tiny_params(seconds=0.2, sdk_trailer=True), seed=3)
    with AnyReader([Path(rows[0]["recording"])]) as reader:
        conn = next(c for c in reader.connections if c.topic.endswith("Depth_0/image/data"))
        _, _, raw = next(iter(reader.messages(connections=[conn])))
        with pytest.raises(Exception, match="size mismatch"):
            reader.deserialize(raw, conn.msgtype)
        msg = reader.deserialize(raw[:-4], conn.msgtype)
        assert msg.header.frame_id == "1"
        assert struct.unpack("<f", raw[-4:])[0] == pytest.approx(0.001)
    assert playback(Path(rows[0]["recording"]))["depth_scale"] == pytest.approx(0.001, rel=1e-6)


def test_ground_truth_depth_lands_on_the_model_surface(sim_bag):
    """Back-project GT-masked depth with the GT pose: points lie on the model within the noise."""
    import cv2
    import trimesh
    from scipy.spatial import cKDTree

    from kneenav_pipeline.lib.camera import Intrinsics, invert_T, transform_points
    from kneenav_pipeline.sim.sensor import D435
    from kneenav_pipeline.params import SensorParams

    root, row = sim_bag
    cam, frames, gt = _gt(root, row["session"])
    pb = playback(Path(row["recording"]))
    d_intr = Intrinsics(**{**cam["depth"], "coeffs": tuple(cam["depth"]["coeffs"])})
    c_intr = Intrinsics(**{**cam["color"], "coeffs": tuple(cam["color"]["coeffs"])})
    sensor = D435.from_params(SensorParams(**cam["sensor_params"]))
    T_color_depth = np.array(cam["T_color_depth"])
    checked = 0
    for bone in ("femur", "tibia"):
        mesh = trimesh.load(root / "preop" / "sub01" / f"{bone}.ply", force="mesh")
        tree = cKDTree(np.vstack([mesh.sample(80000), mesh.vertices]))
        for k, depth in pb["depth_images"].items():
            mask = cv2.imread(str(gt / "masks" / f"{k:06d}.png"), cv2.IMREAD_UNCHANGED)
            pts_d = d_intr.backproject(depth.astype(float))[depth > 0]
            pts_c = transform_points(T_color_depth, pts_d)
            uv = np.round(c_intr.project(pts_c)).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < c_intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c_intr.height)
            label = np.zeros(len(uv), int)
            label[inside] = mask[uv[inside, 1], uv[inside, 0]]
            sel = label == (1 if bone == "femur" else 2)
            if sel.sum() < 20:
                continue
            T_cam_bone = np.array(frames.set_index("frame_number").loc[k, f"T_cam_{bone}"]).reshape(4, 4)
            pts_m = transform_points(invert_T(T_cam_bone), pts_c[sel])
            dist = tree.query(pts_m)[0]
            sigma = sensor.depth_sigma_mm(pts_c[sel, 2])
            # most points within 3 sigma (+ 0.5 mm for the mesh sampling); edges/flying pixels aside
            assert np.mean(dist < 3 * sigma + 0.5) > 0.8, (bone, k, np.median(dist))
            checked += 1
    assert checked >= 5


def test_markers_are_detected_with_their_ids(sim_bag):
    import cv2
    from rosbags.highlevel import AnyReader

    root, row = sim_bag
    manifest = (root / "sessions" / f"{row['session']}.yaml").read_text()
    import yaml

    markers = yaml.safe_load(manifest)["markers"]
    expected = set(markers["femur"]) | set(markers["tibia"])
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, markers["dictionary"])))
    found, frames, foreign = set(), 0, 0
    with AnyReader([Path(row["recording"])]) as reader:
        conn = next(c for c in reader.connections if c.topic.endswith("Color_0/image/data"))
        for _, _, raw in reader.messages(connections=[conn]):
            msg = reader.deserialize(raw, conn.msgtype)
            rgb = np.asarray(msg.data, np.uint8).reshape(msg.height, msg.width, 3)
            _, ids, _ = detector.detectMarkers(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
            if ids is not None:
                # the wound's speckled tissue can decode as a 4x4 code, as real tissue does: rare,
                # and marker_poses names such an id's bone "unknown"
                foreign += bool(set(ids.ravel().tolist()) - expected)
                found |= set(ids.ravel().tolist()) & expected
            frames += 1
    assert frames == row["frames"] and found == expected
    assert foreign <= 0.1 * frames, foreign


def test_reproducible_with_a_seed(tmp_path):
    from kneenav_pipeline.sim.cohort import simulate_cohort

    digests = []
    for run in ("a", "b"):
        rows = simulate_cohort(tmp_path / run, tiny_params(seconds=0.2), seed=7)
        gt = tmp_path / run / "sim" / "s01" / "ground_truth"
        digests.append([hashlib.sha256(Path(rows[0]["recording"]).read_bytes()).hexdigest(),
                        hashlib.sha256((gt / "frames.parquet").read_bytes()).hexdigest(),
                        hashlib.sha256((gt / "masks" / "000003.png").read_bytes()).hexdigest()])
    assert digests[0] == digests[1]
    other = simulate_cohort(tmp_path / "c", tiny_params(seconds=0.2), seed=8)
    assert hashlib.sha256(Path(other[0]["recording"]).read_bytes()).hexdigest() != digests[0][0]
