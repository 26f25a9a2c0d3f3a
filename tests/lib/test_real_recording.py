"""The reader on a recording made by a real D435 with the SDK (librealsense's own test file in
../shared/data/realsense), checked against what pyrealsense2 reads from the same file; and the
copies a user's files differ by: other depth units, none, a .db3 conversion, a cut-off compressed
recording, absolute bag times. Skipped when the shared data folder is absent."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from kneenav_pipeline.lib.recording import RecordingError, RecordingWarning, TruncatedRecordingWarning, open_recording
from kneenav_pipeline.lib.recording_checks import completeness_problems, required_stream_problems
from tests.recordings import cut_off_compressed_copy, playback, real_d435_bag, rewrite_bag


@pytest.fixture(scope="module")
def real_bag() -> Path:
    return real_d435_bag()


@pytest.fixture(scope="module")
def real_playback(real_bag) -> dict:
    return playback(real_bag)


def _read(path: Path) -> tuple[dict, list, list]:
    with open_recording(path) as rec:
        meta = {"format": rec.format, "depth_scale_m": rec.depth_scale_m, "source": rec.depth_scale_source,
                "duration_s": rec.duration_s, "counts": rec.frame_counts, "table": rec.metadata_table(),
                "color": rec.color, "depth": rec.depth, "T_color_depth": rec.T_color_depth,
                "fps": rec.stream("color").fps, "file_version": rec.file_version}
        return meta, list(rec.iter_color()), list(rec.iter_depth())


def _open_fds_on(path: Path) -> list[str]:
    out = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target == str(path):
            out.append(target)
    return out


def _set_depth_units(value: float):
    def edit(topic, msg):
        if topic.endswith("/option/Depth Units/value"):
            msg.data = np.float32(value)
        return msg
    return edit


def test_real_bag_reads_as_pyrealsense2_reads_it(real_bag, real_playback):
    meta, color, depth = _read(real_bag)
    pb = real_playback
    assert meta["source"] == "option 'Depth Units'" and meta["file_version"] == 3
    assert meta["depth_scale_m"] == pytest.approx(pb["depth_scale"], rel=1e-7)
    for ours, theirs in ((meta["depth"], pb["depth_intr"]), (meta["color"], pb["color_intr"])):
        assert (ours.width, ours.height) == (theirs.width, theirs.height)
        assert (ours.fx, ours.fy, ours.ppx, ours.ppy) == pytest.approx(
            (theirs.fx, theirs.fy, theirs.ppx, theirs.ppy), rel=1e-6)
        assert ours.model == "Brown Conrady" and tuple(ours.coeffs) == pytest.approx(tuple(theirs.coeffs))
    assert meta["fps"] == pb["fps"] == 6
    np.testing.assert_allclose(meta["T_color_depth"][:3, 3] / 1000, pb["t_depth_to_color_m"], atol=1e-7)
    np.testing.assert_allclose(meta["T_color_depth"][:3, :3], pb["R_depth_to_color"], atol=1e-6)
    # duration: first to last frame, not from the static messages at 1 ns (pyrealsense2 gives us)
    assert meta["duration_s"] == pytest.approx(pb["duration_s"], abs=2e-6)
    assert meta["duration_s"] == pytest.approx(0.1679, abs=1e-4)
    assert meta["counts"] == {"depth": 2, "color": 1}
    table = meta["table"].set_index("kind")
    assert table.loc["depth", "expected_frames"] == 2 and table.loc["depth", "dropped_frames"] == 0
    assert table.loc["color", "expected_frames"] == 1 and table.loc["color", "dropped_frames"] == 0
    # frame numbers and camera timestamps (ms) of every frame pyrealsense2 delivered
    ours = {"depth": {f.frame_number: f for f in depth}, "color": {f.frame_number: f for f in color}}
    assert sorted(ours["depth"]) == [169, 170] and sorted(ours["color"]) == [162]
    for kind in ("depth", "color"):
        assert pb[f"{kind}_stamps"], f"pyrealsense2 played no {kind} frame"
        for number, stamp_ms in pb[f"{kind}_stamps"].items():
            assert ours[kind][number].t_ns == pytest.approx(stamp_ms * 1e6, abs=1e3)
            assert np.array_equal(ours[kind][number].pixels, pb[f"{kind}_images"][number])
    assert not required_stream_problems(meta["table"]) and not completeness_problems(meta["table"])


@pytest.mark.parametrize("units", [0.0001, 0.00025])
def test_depth_units_of_the_file_are_read_as_pyrealsense2_reads_them(real_bag, tmp_path, units):
    """A D405 / L515 / user setting writes other depth units under the older spelling."""
    copy = rewrite_bag(real_bag, tmp_path / "units.bag", edit=_set_depth_units(units))
    meta, _, _ = _read(copy)
    assert meta["depth_scale_m"] == pytest.approx(units, rel=1e-6)
    assert meta["depth_scale_m"] == pytest.approx(playback(copy)["depth_scale"], rel=1e-6)
    assert not required_stream_problems(meta["table"])


def test_a_file_without_depth_units_is_read_with_a_warning_and_says_so(real_bag, tmp_path):
    copy = rewrite_bag(real_bag, tmp_path / "nounits.bag", drop=["option/Depth Units/"])
    with pytest.warns(RecordingWarning, match="declares no depth units"):
        meta, _, _ = _read(copy)
    assert meta["depth_scale_m"] == 0.001 and meta["source"].startswith("assumed 0.001 m")
    assert (meta["table"]["depth_scale_source"] == meta["source"]).all()
    assert completeness_problems(meta["table"]) == [f"depth scale {meta['source']}"]
    assert not required_stream_problems(meta["table"])


def test_db3_conversion_gives_the_bags_frame_numbers_timestamps_and_pixels(real_bag, tmp_path):
    from kneenav_pipeline.sim.realsense_writer import convert_bag_to_db3

    db3 = convert_bag_to_db3(real_bag, tmp_path / "real.db3")
    bag_meta, bag_color, bag_depth = _read(real_bag)
    db3_meta, db3_color, db3_depth = _read(db3)
    assert db3_meta["format"] == "db3" and db3_meta["source"] == "option 'Depth_Units'"
    assert db3_meta["depth_scale_m"] == pytest.approx(bag_meta["depth_scale_m"], rel=1e-6)
    assert db3_meta["duration_s"] == pytest.approx(bag_meta["duration_s"], abs=1e-9)
    assert db3_meta["counts"] == bag_meta["counts"]
    for a, b in ((bag_color, db3_color), (bag_depth, db3_depth)):
        assert [(f.frame_number, f.t_ns) for f in a] == [(f.frame_number, f.t_ns) for f in b]
        assert all(np.array_equal(x.pixels, y.pixels) for x, y in zip(a, b))     # PNG in .db3: lossless


def test_cut_off_lz4_recording_is_read_up_to_the_damage(real_bag, tmp_path):
    """The recorder was killed while writing its last LZ4 chunk: no index, the chunk's length 0.
    The real file re-chunked (its messages, rosbags' LZ4) so that the last chunk holds depth 170."""
    chunked = rewrite_bag(real_bag, tmp_path / "chunked.bag", lz4_chunk_bytes=1_000_000)
    for keep in (0.0, 0.5):
        cut = cut_off_compressed_copy(chunked, tmp_path / f"cut{keep}.bag", keep)
        with pytest.warns(TruncatedRecordingWarning, match="recovered 1 color and 1 depth frames"):
            rec = open_recording(cut)
        with rec:
            assert rec.truncated and rec.depth_scale_m == pytest.approx(0.001, rel=1e-6)
            assert [f.frame_number for f in rec.iter_depth()] == [169]
            assert [f.frame_number for f in rec.iter_color()] == [162]
            assert bool(rec.metadata_table()["truncated"].iloc[0])
        assert not _open_fds_on(cut)
    # the same chunk cut when its bytes were all written but its length was not: all of it
    whole = cut_off_compressed_copy(chunked, tmp_path / "cut1.bag", 1.0)
    with pytest.warns(TruncatedRecordingWarning), open_recording(whole) as rec:
        assert [f.frame_number for f in rec.iter_depth()] == [169, 170]
    assert not _open_fds_on(whole)


def test_cut_off_real_recording_without_its_color_extrinsics_is_one_line_and_closes_the_file(real_bag, tmp_path):
    """The SDK writes a stream's extrinsics when its first frame arrives: cut in the real file's
    second chunk, the color stream's tf is gone, and nothing usable precedes the damage."""
    cut = cut_off_compressed_copy(real_bag, tmp_path / "cut.bag", 0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ResourceWarning)
        with pytest.raises(RecordingError) as e:
            open_recording(cut)
    text = str(e.value)
    assert "\n" not in text and str(cut) in text
    assert "nothing usable precedes the damage" in text and "extrinsics" in text
    assert not _open_fds_on(cut)


def test_duration_is_first_to_last_frame_and_implausible_spans_fail_the_check(real_bag, tmp_path):
    """Frames at absolute bag times (a recorder on the wall clock) beside static messages at 1 ns:
    the duration is still the frames' span. A frame 30 h after the others fails the check."""
    epoch_ns = 1_266_874_889 * 10**9
    shifted = rewrite_bag(real_bag, tmp_path / "abs.bag", retime=lambda topic, t: t if t <= 1 else t + epoch_ns)
    meta, _, _ = _read(shifted)
    assert meta["duration_s"] == pytest.approx(0.1679, abs=1e-4)
    assert not required_stream_problems(meta["table"])

    def jump(topic, t):
        return t + 30 * 3600 * 10**9 if t == 167_934_700 else t       # the second depth frame
    late = rewrite_bag(real_bag, tmp_path / "late.bag", retime=jump)
    meta, _, _ = _read(late)
    problems = required_stream_problems(meta["table"])
    assert any("duration" in p and "implausible" in p for p in problems)
    assert any(p.startswith("Depth_0: 2 frames") and "implausible" in p for p in problems)
