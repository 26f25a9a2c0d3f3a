"""The recording reader on simulated files, and its one-line errors on bad files."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from kneenav_pipeline.lib.frames import extract_frames
from kneenav_pipeline.lib.recording import RecordingError, open_recording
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


def test_bad_recordings_give_one_line_errors(tmp_path):
    not_bag = tmp_path / "notes.bag"
    not_bag.write_text("hello")
    cases = [(tmp_path / "absent.bag", "does not exist"), (not_bag, "is not a RealSense .bag or .db3 file")]
    good = _tiny_bag(tmp_path / "good.bag")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    cases.append((cut, "truncated or corrupt"))
    cases.append((_tiny_bag(tmp_path / "nodepth.bag", drop_depth=True), "has no depth stream"))
    cases.append((_tiny_bag(tmp_path / "nocolor.bag", drop_color=True), "has no color stream"))
    for path, message in cases:
        with pytest.raises(RecordingError) as e:
            open_recording(path)
        text = str(e.value)
        assert message in text and str(path) in text and "\n" not in text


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
