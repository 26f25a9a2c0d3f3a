"""The recording reader on simulated files, and its one-line errors on bad files."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from kneenav_pipeline.lib.frames import extract_frames
from kneenav_pipeline.lib.recording import RecordingError, TruncatedRecordingWarning, open_recording
from tests.recordings import rewrite_bag, tiny_bag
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


def _set_color_encoding(encoding):
    def edit(topic, msg):
        if topic.endswith("Color_0/image/data"):
            msg.encoding = encoding
        return msg
    return edit


def test_recording_with_imu_streams_reads_video_and_lists_imu(tmp_path):
    path = rewrite_bag(tiny_bag(tmp_path / "good.bag"), tmp_path / "imu.bag", add_imu=True)
    with open_recording(path) as rec:
        assert {s.kind for s in rec.streams} == {"color", "depth", "gyro"}
        assert rec.stream("gyro").fps == 200
        assert rec.frame_counts == {"color": 3, "depth": 3}
        assert len(list(rec.iter_color())) == 3 and len(list(rec.iter_depth())) == 3
        assert "gyro" in set(rec.metadata_table()["kind"])


def test_bgr_color_is_returned_as_rgb(tmp_path):
    good = tiny_bag(tmp_path / "good.bag")

    def edit(topic, msg):
        if topic.endswith("Color_0/image/data"):
            data = np.zeros((12, 16, 3), np.uint8)
            data[..., 0] = 200                          # blue in BGR order
            msg.encoding, msg.data = "bgr8", data.ravel()
        return msg

    with open_recording(rewrite_bag(good, tmp_path / "bgr.bag", edit=edit)) as rec:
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
    good = tiny_bag(tmp_path / "good.bag")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    cases.append((cut, "truncated or corrupt"))
    stub = tmp_path / "stub.bag"                        # cut inside the static block: nothing usable
    stub.write_bytes(good.read_bytes()[:600])
    cases.append((stub, "nothing usable precedes the damage"))
    cases.append((rewrite_bag(good, tmp_path / "nocaminfo.bag", drop=["Color_0/info/camera_info"]),
                  "has no camera_info for stream Color_0"))
    cases.append((rewrite_bag(good, tmp_path / "notf.bag", drop=["/tf/"]), "has no depth-to-color extrinsics"))
    cases.append((tiny_bag(tmp_path / "nodepth.bag", drop_depth=True), "has no depth stream"))
    cases.append((tiny_bag(tmp_path / "nocolor.bag", drop_color=True), "has no color stream"))
    for path, message in cases:
        with pytest.raises(RecordingError) as e:
            open_recording(path)
        text = str(e.value)
        assert message in text and str(path) in text and "\n" not in text


def test_unknown_encoding_is_a_one_line_error_on_the_first_frame(tmp_path):
    path = rewrite_bag(tiny_bag(tmp_path / "good.bag"), tmp_path / "bayer.bag",
                        edit=_set_color_encoding("bayer_rggb8"))
    with open_recording(path) as rec, pytest.raises(RecordingError) as e:
        next(rec.iter_color())
    assert str(e.value) == f"recording {path}: color stream has unknown encoding 'bayer_rggb8'"


def test_a_frame_smaller_than_its_encoding_says_is_a_one_line_error(tmp_path):
    """rgb8 pixels (3 bytes each) labelled as a 4-byte encoding: the rows are too short."""
    path = rewrite_bag(tiny_bag(tmp_path / "good.bag"), tmp_path / "rgba.bag", edit=_set_color_encoding("rgba8"))
    with open_recording(path) as rec, pytest.raises(RecordingError, match="step 48 < 16 px x 4 bytes"):
        next(rec.iter_color())


@pytest.mark.parametrize("encoding,cv_code", [("yuyv", "COLOR_RGB2YUV_YUYV"), ("yuv422", "COLOR_RGB2YUV_UYVY")])
def test_yuv422_color_is_converted_to_rgb(tmp_path, encoding, cv_code):
    """YUYV (rs2 YUYV, the D435 RGB sensor's native format) and yuv422 (librealsense's name for
    UYVY) frames decode to the RGB that cv2 encoded."""
    rgb = np.zeros((12, 16, 3), np.uint8)
    rgb[:, :8] = (200, 40, 40)
    rgb[:, 8:] = (30, 180, 60)
    yuv = cv2.cvtColor(rgb, getattr(cv2, cv_code))          # (12, 16, 2): 2 bytes a pixel

    def edit(topic, msg):
        if topic.endswith("Color_0/image/data"):
            msg.encoding, msg.step, msg.data = encoding, 32, np.ascontiguousarray(yuv).ravel()
        return msg

    with open_recording(rewrite_bag(tiny_bag(tmp_path / "good.bag"), tmp_path / "yuv.bag", edit=edit)) as rec:
        got = next(rec.iter_color()).pixels
    assert got.shape == (12, 16, 3)
    assert np.abs(got.astype(int) - rgb).max() <= 3


def test_frames_at_10fps_are_the_source_frames_with_matched_depth(sim_bag, tmp_path):
    import json

    root, row = sim_bag
    cam = json.loads((root / "sim" / row["session"] / "ground_truth" / "camera.json").read_text())
    offset_ms = cam["depth_time_offset_ns"] / 1e6           # 8 ms on the D435 model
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
        assert r.depth_frame_number == r.color_frame_number and r.color_depth_offset_ms == pytest.approx(offset_ms)
    assert not table["depth_missing"].any()
    assert not list((tmp_path / "frames").glob(".*"))                # no temporary folder left
