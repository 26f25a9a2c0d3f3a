"""The recording reader on simulated files, and its one-line errors on bad files."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from kneenav_pipeline.lib.frames import extract_frames
from kneenav_pipeline.lib.recording import RecordingError, TruncatedRecordingWarning, _typestores, open_recording
from kneenav_pipeline.lib.camera import Intrinsics, make_T
from kneenav_pipeline.sim.realsense_writer import RealSenseBagWriter
from tests.sim.conftest import sim_bag, sim_db3_trailer  # noqa: F401  (session fixtures)


@pytest.mark.parametrize("which", ["sim_bag", "sim_db3_trailer"])
def test_open_recording_reads_metadata_and_frames(which, request):
    root, row = request.getfixturevalue(which)
    with open_recording(row["recording"]) as rec:
        assert rec.format == Path(row["recording"]).suffix[1:]
        assert rec.depth_scale_m == pytest.approx(0.001, rel=1e-6)
        assert (rec.color.width, rec.depth.width) == (320, 212)
        np.testing.assert_allclose(rec.T_color_depth[:3, 3], [-15.0, 0, 0], atol=1e-6)
        assert rec.frame_counts == {"color": row["frames"], "depth": row["frames"]}
        depth = list(rec.iter_depth())
        assert len(depth) == row["frames"] and depth[0].pixels.dtype == np.uint16
        assert (depth[1].t_ns - depth[0].t_ns) == pytest.approx(1e9 / 30, abs=2)
        table = rec.metadata_table()
        assert set(table["kind"]) == {"color", "depth"} and (table["dropped_frames"] == 0).all()


def _tiny_bag(path, drop_depth=False, drop_color=False, drop_tf=False, encoding_color="rgb8", n=3):
    d, c = Intrinsics.from_hfov(16, 12, 87), Intrinsics.from_hfov(16, 12, 69)
    w = RealSenseBagWriter(path, depth=d, color=c, fps=30, T_color_depth=make_T(t=[-15, 0, 0]))
    with w:
        for i in range(n):
            if not drop_depth:
                w.write_depth(i, i * 33_333_333, np.full((12, 16), 500, np.uint16))
            if not drop_color:
                w.write_color(i, i * 33_333_333, np.zeros((12, 16, 3), np.uint8))
    return path


def _rewrite_bag(src, dst, drop=(), edit=None, add_imu=False):
    """Copy a bag message by message, dropping topics that contain a string in ``drop``,
    editing messages with ``edit(topic, msg)``, and optionally adding a D435i gyro stream."""
    from rosbags.rosbag1 import Reader, Writer

    ts = _typestores()[0]
    conns = {}
    with Reader(src) as r, Writer(dst) as w:
        def conn(topic, msgtype):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            return conns[topic]

        for c, t, raw in r.messages():
            if any(d in c.topic for d in drop):
                continue
            if edit is not None:
                msg = ts.deserialize_ros1(raw, c.msgtype)
                msg = edit(c.topic, msg)
                raw = ts.serialize_ros1(msg, c.msgtype)
            w.write(conn(c.topic, c.msgtype), t, raw)
        if add_imu:
            T = ts.types
            base = "/device_0/sensor_2/Gyro_0"
            w.write(conn(f"{base}/info", "realsense_msgs/msg/StreamInfo"), 1,
                    ts.serialize_ros1(T["realsense_msgs/msg/StreamInfo"](fps=200, encoding="xyz32f",
                                                                         is_recommended=True),
                                      "realsense_msgs/msg/StreamInfo"))
            for i in range(20):
                v = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.01 * i, z=0.0)
                q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
                stamp = T["builtin_interfaces/msg/Time"](sec=1, nanosec=i * 5_000_000)
                imu = T["sensor_msgs/msg/Imu"](
                    header=T["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id=""), orientation=q,
                    orientation_covariance=np.zeros(9), angular_velocity=v,
                    angular_velocity_covariance=np.zeros(9), linear_acceleration=v,
                    linear_acceleration_covariance=np.zeros(9))
                w.write(conn(f"{base}/imu/data", "sensor_msgs/msg/Imu"), 1_000_000 + i * 5_000_000,
                        ts.serialize_ros1(imu, "sensor_msgs/msg/Imu"))
    return dst


def _set_color_encoding(encoding):
    def edit(topic, msg):
        if topic.endswith("Color_0/image/data"):
            msg.encoding = encoding
        return msg
    return edit


def test_recording_with_imu_streams_reads_video_and_lists_imu(tmp_path):
    path = _rewrite_bag(_tiny_bag(tmp_path / "good.bag"), tmp_path / "imu.bag", add_imu=True)
    with open_recording(path) as rec:
        assert {s.kind for s in rec.streams} == {"color", "depth", "gyro"}
        assert rec.stream("gyro").fps == 200
        assert rec.frame_counts == {"color": 3, "depth": 3}
        assert len(list(rec.iter_color())) == 3 and len(list(rec.iter_depth())) == 3
        assert "gyro" in set(rec.metadata_table()["kind"])


def test_bgr_color_is_returned_as_rgb(tmp_path):
    good = _tiny_bag(tmp_path / "good.bag")

    def edit(topic, msg):
        if topic.endswith("Color_0/image/data"):
            data = np.zeros((12, 16, 3), np.uint8)
            data[..., 0] = 200                          # blue in BGR order
            msg.encoding, msg.data = "bgr8", data.ravel()
        return msg

    with open_recording(_rewrite_bag(good, tmp_path / "bgr.bag", edit=edit)) as rec:
        rgb = next(rec.iter_color()).pixels
    assert rgb[0, 0].tolist() == [0, 0, 200]


def test_truncated_recording_is_read_up_to_the_damage(sim_bag, sim_db3_trailer, tmp_path):
    for _, row in (sim_bag, sim_db3_trailer):
        src = Path(row["recording"])
        cut = tmp_path / f"cut{src.suffix}"
        cut.write_bytes(src.read_bytes()[: int(src.stat().st_size * 0.6)])
        with pytest.warns(TruncatedRecordingWarning, match=r"truncated; recovered \d+ color and \d+ depth"):
            rec = open_recording(cut)
        with rec:
            assert rec.truncated
            n_color = rec.frame_counts["color"]
            assert 0.4 * row["frames"] <= n_color < row["frames"]
            with open_recording(src) as full:
                expected = [f.pixels for f, _ in zip(full.iter_color(), range(n_color))]
            got = [f.pixels for f in rec.iter_color()]
            assert len(got) == n_color and all(np.array_equal(a, b) for a, b in zip(got, expected))
            assert len(list(rec.iter_depth())) == rec.frame_counts["depth"]
            assert bool(rec.metadata_table()["truncated"].iloc[0])
            table = extract_frames(rec, tmp_path / "frames" / src.suffix[1:], fps=10)
        assert len(table) == pytest.approx(n_color / 3, abs=1)


def test_bad_recordings_give_one_line_errors(tmp_path):
    not_bag = tmp_path / "notes.bag"
    not_bag.write_text("hello")
    cases = [(tmp_path / "absent.bag", "does not exist"), (not_bag, "is not a RealSense .bag or .db3 file")]
    good = _tiny_bag(tmp_path / "good.bag")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    cases.append((cut, "truncated or corrupt"))
    stub = tmp_path / "stub.bag"                        # cut inside the static block: nothing usable
    stub.write_bytes(good.read_bytes()[:600])
    cases.append((stub, "nothing usable precedes the damage"))
    cases.append((_rewrite_bag(good, tmp_path / "nocaminfo.bag", drop=["Color_0/info/camera_info"]),
                  "has no camera_info for stream Color_0"))
    cases.append((_rewrite_bag(good, tmp_path / "notf.bag", drop=["/tf/"]), "has no depth-to-color extrinsics"))
    cases.append((_tiny_bag(tmp_path / "nodepth.bag", drop_depth=True), "has no depth stream"))
    cases.append((_tiny_bag(tmp_path / "nocolor.bag", drop_color=True), "has no color stream"))
    for path, message in cases:
        with pytest.raises(RecordingError) as e:
            open_recording(path)
        text = str(e.value)
        assert message in text and str(path) in text and "\n" not in text


def test_unknown_encoding_is_a_one_line_error_on_the_first_frame(tmp_path):
    path = _rewrite_bag(_tiny_bag(tmp_path / "good.bag"), tmp_path / "yuyv.bag", edit=_set_color_encoding("yuyv"))
    with open_recording(path) as rec, pytest.raises(RecordingError) as e:
        next(rec.iter_color())
    assert str(e.value) == f"recording {path}: color stream has unknown encoding 'yuyv'"


def test_frames_at_10fps_are_the_source_frames_with_matched_depth(sim_bag, tmp_path):
    root, row = sim_bag
    with open_recording(row["recording"]) as rec:
        table = extract_frames(rec, tmp_path / "frames" / "s01", fps=10)
        color = {f.frame_number: f.pixels for f in rec.iter_color()}
        depth = {f.frame_number: f.pixels for f in rec.iter_depth()}
    assert len(table) == 5                            # 0.5 s at 10 fps
    assert list(table["color_frame_number"]) == [1, 4, 7, 10, 13]
    for _, r in table.iterrows():
        img = cv2.imread(str(tmp_path / "frames" / "s01" / r.color_path))[..., ::-1]
        assert np.array_equal(img, color[r.color_frame_number])        # lossless, the right frame
        d = cv2.imread(str(tmp_path / "frames" / "s01" / r.depth_path), cv2.IMREAD_UNCHANGED)
        assert d.dtype == np.uint16 and np.array_equal(d, depth[r.depth_frame_number])
        assert r.depth_frame_number == r.color_frame_number and r.color_depth_offset_ms == pytest.approx(1.0)
    assert not table["depth_missing"].any()
    assert not list((tmp_path / "frames").glob(".*"))                # no temporary folder left
