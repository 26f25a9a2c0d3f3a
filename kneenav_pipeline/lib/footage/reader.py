"""Frames of any footage at a fixed rate, streamed one at a time (memory bounded).

Three kinds of input:

- a video file (anything FFmpeg demuxes: mp4, mov, mkv, avi, ...): decoded by FFmpeg with its
  ``fps`` filter (the ingest's rate rule) into raw RGB on a pipe. FFmpeg applies the container's
  display rotation (a phone held upright stores landscape pixels and a 90 degree rotation), so a
  frame is what a player shows, portrait or landscape; its size is read from the first frame.
- a folder of images (png/jpg/jpeg, any case): every image in name order, each at its own size.
  No time base: ``time_s`` is NaN.
- a RealSense ``.bag``/``.db3``: its color stream through the same slot rule as ingest (a dropped
  source frame repeats the previous one; output k is the source slot FFmpeg's fps filter keeps,
  :func:`..frames.kept_source_frame`), so its frame numbers are the ``frames`` asset's.

``every`` keeps every n-th frame of the fixed-rate sequence (``index`` counts the kept ones).
Unreadable input raises :class:`..errors.InputError` with one line.
"""

from __future__ import annotations

import math
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputError
from ..frames import ffmpeg_executable

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
REALSENSE_SUFFIXES = (".bag", ".db3")


@dataclass(frozen=True)
class FootageFrame:
    """One frame: ``index`` (0.. over the kept frames), ``name`` (the output files' stem: the
    image's stem for a folder, else ``NNNNNN`` = index), ``time_s`` (seconds from the start of the
    input, NaN for a folder), ``source_frame`` (the recording's color frame number, the image's
    position in the folder, or the fixed-rate frame number of a video), ``rgb`` (H,W,3) uint8, or
    None with ``problem`` saying why (an image that cannot be decoded: skipped, not fatal)."""

    index: int
    name: str
    time_s: float
    source_frame: int
    rgb: np.ndarray | None
    problem: str = ""


@dataclass
class Footage:
    """An opened input: ``kind`` ("video" | "images" | "realsense"), ``expected_frames`` (for a
    progress bar; a video's is estimated from its duration), ``frame_rate`` (frames per second of
    the kept sequence, for the overlay video)."""

    path: Path
    kind: str
    fps: float
    every: int
    expected_frames: int | None
    frame_rate: float
    _frames: object = None

    def frames(self) -> Iterator[FootageFrame]:
        return self._frames()


def open_footage(path: str | Path, *, fps: float = 10.0, every: int = 1, ffmpeg_exe: str | None = None) -> Footage:
    """Open a video, an image folder or a RealSense file (see the module docstring)."""
    path = Path(path).expanduser()
    if fps <= 0 or every < 1:
        raise InputError(f"--fps must be > 0 and --every >= 1 (got {fps}, {every})")
    if not path.exists():
        raise InputError(f"{path} does not exist")
    if path.is_dir():
        return _image_folder(path, fps, every)
    if path.suffix.lower() in REALSENSE_SUFFIXES:
        return _realsense(path, fps, every)
    return _video(path, fps, every, ffmpeg_exe)


def _image_folder(folder: Path, fps: float, every: int) -> Footage:
    from ..images import read_rgb

    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(f"{folder} has no images ({', '.join(IMAGE_SUFFIXES)})")
    kept = list(range(0, len(files), every))

    def frames():
        for k, position in enumerate(kept):
            try:
                rgb, problem = read_rgb(files[position]), ""
            except InputError as e:
                rgb, problem = None, str(e)
            yield FootageFrame(k, files[position].stem, math.nan, position, rgb, problem)
    return Footage(folder, "images", fps, every, len(kept), fps / every, frames)


def _realsense(path: Path, fps: float, every: int) -> Footage:
    from ..frames import fixed_rate_frames
    from ..recording import open_recording

    with open_recording(path) as rec:          # the reader's own one-line errors for a bad file
        src_fps = rec.stream("color").fps or 30.0
        n_color = rec.frame_counts.get("color", 0)

    def frames():
        with open_recording(path) as rec:
            for k, f in fixed_rate_frames(rec.iter_color(), src_fps, fps):
                if k % every == 0:
                    yield FootageFrame(k // every, f"{k // every:06d}", k / fps, f.frame_number, f.pixels)
    expected = int(math.ceil(n_color * fps / src_fps / every)) if n_color else None
    return Footage(path, "realsense", fps, every, expected, fps / every, frames)


def _last_line(stderr: bytes) -> str:
    lines = [x for x in stderr.decode(errors="replace").strip().splitlines() if x.strip()]
    return lines[-1].strip() if lines else "no video stream FFmpeg can decode"


def probe_video(path: Path, ffmpeg_exe: str | None = None) -> tuple[int, int, float | None]:
    """(width, height, duration_s or None) of a video as FFmpeg decodes it (display rotation
    applied): the first frame is decoded to PNG and its header read, so the size is the one the
    raw frames will have. InputError when FFmpeg cannot decode a video frame."""
    import cv2

    proc = subprocess.run([ffmpeg_executable(ffmpeg_exe), "-hide_banner", "-nostdin", "-i", str(path), "-map", "0:v:0",
                           "-frames:v", "1", "-f", "image2pipe", "-c:v", "png", "pipe:"], capture_output=True)
    img = cv2.imdecode(np.frombuffer(proc.stdout, np.uint8), cv2.IMREAD_UNCHANGED) if proc.stdout else None
    if proc.returncode != 0 or img is None:
        raise InputError(f"{path} cannot be read as a video: {_last_line(proc.stderr)}")
    m = re.search(rb"Duration: (\d+):(\d\d):(\d\d(?:\.\d+)?)", proc.stderr)
    duration = int(m.group(1)) * 3600 + int(m.group(2)) * 60 + float(m.group(3)) if m else None
    return int(img.shape[1]), int(img.shape[0]), duration


def _video(path: Path, fps: float, every: int, ffmpeg_exe: str | None) -> Footage:
    width, height, duration = probe_video(path, ffmpeg_exe)
    nbytes = width * height * 3

    def frames():
        proc = subprocess.Popen([ffmpeg_executable(ffmpeg_exe), "-hide_banner", "-nostdin", "-loglevel", "error",
                                 "-i", str(path), "-map", "0:v:0", "-vf", f"fps={fps}", "-f", "rawvideo",
                                 "-pix_fmt", "rgb24", "pipe:"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            k = 0
            while True:
                buf = proc.stdout.read(nbytes)
                if len(buf) < nbytes:
                    break
                if k % every == 0:
                    rgb = np.frombuffer(buf, np.uint8).reshape(height, width, 3)
                    yield FootageFrame(k // every, f"{k // every:06d}", k / fps, k, rgb)
                k += 1
        finally:
            proc.stdout.close()
            err = proc.stderr.read()
            proc.stderr.close()
            code = proc.wait()
        if code != 0:
            raise InputError(f"FFmpeg stopped decoding {path}: {_last_line(err)}")
    expected = int(math.ceil(duration * fps / every)) if duration else None
    return Footage(path, "video", fps, every, expected, fps / every, frames)
