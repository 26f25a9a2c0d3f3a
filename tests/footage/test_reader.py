"""Footage readers: the fixed-rate rule, image folders with a bad file, videos FFmpeg cannot read,
the display rotation of a phone's video."""

import subprocess

import cv2
import numpy as np
import pytest

from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.lib.footage.reader import open_footage, probe_video
from kneenav_pipeline.lib.frames import ffmpeg_executable, fixed_rate_frames, kept_source_frame, rate_slots
from kneenav_pipeline.lib.recording import Frame


def _frames(numbers, fps=30.0):
    return [Frame(n, int(round(n * 1e9 / fps)), np.zeros((1, 1, 3), np.uint8)) for n in numbers]


def test_fixed_rate_frames_follow_the_ingest_slots_with_a_drop():
    # 30 fps, frames 7 and 8 dropped, a duplicate timestamp of 12: slots repeat 6 twice, 12 once kept
    src = _frames([n for n in range(31) if n not in (7, 8)])
    src.insert(12, Frame(12, src[10].t_ns, np.zeros((1, 1, 3), np.uint8)))
    slots = [f.frame_number for _, f in rate_slots(src, 30.0)]
    assert slots[:10] == [0, 1, 2, 3, 4, 5, 6, 6, 6, 9] and len(slots) == 31
    kept = [(k, f.frame_number) for k, f in fixed_rate_frames(src, 30.0, 10.0)]
    # output k keeps slot floor((k + 0.5) * 3): 1, 4, 7 (a repeat of 6), 10, ...
    assert kept[:4] == [(0, 1), (1, 4), (2, 6), (3, 10)]
    assert [k for k, _ in kept] == list(range(len(kept)))
    assert all(slots[kept_source_frame(k, 30.0, 10.0)] == n for k, n in kept)


def test_image_folder_in_name_order_with_every_and_a_skipped_file(tmp_path):
    for k in range(5):
        cv2.imwrite(str(tmp_path / f"img_{k:02d}.png"), np.full((6, 8, 3), 40 * k, np.uint8))
    (tmp_path / "img_02.png").write_bytes(b"not a png")
    (tmp_path / "notes.txt").write_text("ignored")
    footage = open_footage(tmp_path, every=2)
    frames = list(footage.frames())
    assert footage.kind == "images" and footage.expected_frames == 3
    assert [f.name for f in frames] == ["img_00", "img_02", "img_04"]
    assert [f.source_frame for f in frames] == [0, 2, 4]
    assert frames[1].rgb is None and "cannot be read as an image" in frames[1].problem
    assert frames[2].rgb.shape == (6, 8, 3) and frames[2].rgb[0, 0, 0] == 160 and np.isnan(frames[0].time_s)


def test_bad_inputs_are_one_line_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="has no images"):
        open_footage(tmp_path / "empty")
    bad = tmp_path / "clip.mp4"
    bad.write_bytes(b"\0" * 1000)
    with pytest.raises(InputError, match="cannot be read as a video") as e:
        open_footage(bad)
    assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="does not exist"):
        open_footage(tmp_path / "missing.mov")
    with pytest.raises(InputError, match="--fps"):
        open_footage(tmp_path / "empty", fps=0)


def _encode(pattern: str, out, *args, pre=()):
    subprocess.run([ffmpeg_executable(), "-hide_banner", "-loglevel", "error", "-y", *pre, "-framerate", "10",
                    "-i", pattern, *args, str(out)], check=True)


def test_video_frames_at_the_asked_rate_and_display_rotation_applied(tmp_path):
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(12)]
    for k, im in enumerate(imgs):
        cv2.imwrite(str(tmp_path / f"{k:06d}.png"), im[..., ::-1])
    # lossless RGB H.264: the decoded frames are the pixels written
    _encode(str(tmp_path / "%06d.png"), tmp_path / "land.mp4", "-c:v", "libx264rgb", "-qp", "0")
    frames = list(open_footage(tmp_path / "land.mp4", fps=5.0).frames())
    assert probe_video(tmp_path / "land.mp4")[:2] == (64, 48)
    assert [f.time_s for f in frames] == [k / 5.0 for k in range(6)]
    # FFmpeg's fps filter gives output k the source frame shown at k / 5 s: source frame 2k
    assert all(np.array_equal(f.rgb, imgs[2 * k]) for k, f in enumerate(frames))
    # a phone's portrait clip: pixels stored turned (48 wide, 64 high) with a display rotation;
    # FFmpeg shows them upright, and so do we
    for k, im in enumerate(imgs):
        cv2.imwrite(str(tmp_path / f"r{k:06d}.png"), np.ascontiguousarray(np.rot90(im, 1)[..., ::-1]))
    _encode(str(tmp_path / "r%06d.png"), tmp_path / "stored.mov", "-c:v", "libx264rgb", "-qp", "0")
    subprocess.run([ffmpeg_executable(), "-hide_banner", "-loglevel", "error", "-y", "-display_rotation", "-90",
                    "-i", str(tmp_path / "stored.mov"), "-c", "copy", str(tmp_path / "rotated.mov")], check=True)
    first = next(open_footage(tmp_path / "rotated.mov", fps=10.0).frames())
    assert first.rgb.shape == (48, 64, 3) and np.array_equal(first.rgb, imgs[0])
    stored = next(open_footage(tmp_path / "stored.mov", fps=10.0).frames())
    assert stored.rgb.shape == (64, 48, 3)                     # portrait as stored, portrait read
