"""What ``kneenav predict`` writes per frame, and the overlay video.

Per frame ``NAME`` (see :class:`.reader.FootageFrame`): ``masks/NAME.png`` (8-bit, 0 background,
1 femur, 2 tibia, at the input's resolution) and ``overlays/NAME.png`` (femur yellow, tibia cyan,
landmarks red; with a label: true positives green, false positives red, false negatives blue, as
the pipeline's overlays). One table row per frame (:func:`frame_row`). ``overlay.mp4``: the
overlays as H.264 (yuv420p, what every player plays) at the kept frame rate; frames of another
size than the first are letterboxed into the first one's.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np

from ..errors import KneeNavError


def landmark_columns(key: str, guess) -> dict:
    """Table columns of one landmark guess: ``{bone}_{name}_u0``/``v0`` (and ``u1``/``v1`` for a
    line), px in the frame; ``_confidence``; NaN where it was not found."""
    stem = key.replace("/", "_")
    n = 2 if guess.kind == "line" else 1
    pts = guess.points_px if guess.points_px is not None else np.full((n, 2), np.nan)
    cols = {}
    for j in range(n):
        cols[f"{stem}_u{j}"], cols[f"{stem}_v{j}"] = float(pts[j, 0]), float(pts[j, 1])
    cols[f"{stem}_confidence"] = guess.confidence
    return cols


def frame_row(frame, prediction) -> dict:
    """One table row: frame identity and time, size, bone pixels, mean confidence per class and
    the landmark columns."""
    h, w = prediction.mask.shape
    row = {"frame_index": frame.index, "name": frame.name, "time_s": frame.time_s,
           "source_frame": frame.source_frame, "width": w, "height": h,
           "femur_px": int((prediction.mask == 1).sum()), "tibia_px": int((prediction.mask == 2).sum()),
           "femur_confidence": prediction.confidence["femur"], "tibia_confidence": prediction.confidence["tibia"],
           "mask_path": f"masks/{frame.name}.png", "overlay_path": f"overlays/{frame.name}.png"}
    for key, guess in prediction.landmarks.items():
        row.update(landmark_columns(key, guess))
    return row


def overlay_image(rgb: np.ndarray, prediction, label: np.ndarray | None = None) -> np.ndarray:
    """(H,W,3) uint8 RGB: the mask tinted on the frame (:func:`..segmentation.metrics.overlay`)
    with the landmarks drawn (:func:`..landmarks.evaluation.draw_landmarks`, in red)."""
    from ..landmarks.evaluation import draw_landmarks
    from ..segmentation.metrics import overlay

    bgr = np.ascontiguousarray(overlay(rgb, prediction.mask, label)[..., ::-1])
    draw_landmarks(bgr, {k: {"dl": g.points_px} for k, g in prediction.landmarks.items() if g.points_px is not None})
    return np.ascontiguousarray(bgr[..., ::-1])


def write_rgb_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    from ..atomic import atomic_path

    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1])):
            raise OSError(f"cannot write {path}")


def letterbox(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """``rgb`` scaled to fit (width, height) keeping its aspect, centred on black."""
    import cv2

    h, w = rgb.shape[:2]
    if (w, h) == (width, height):
        return rgb
    s = min(width / w, height / h)
    nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
    out = np.zeros((height, width, 3), np.uint8)
    y0, x0 = (height - nh) // 2, (width - nw) // 2
    out[y0:y0 + nh, x0:x0 + nw] = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA)
    return out


class OverlayVideo:
    """An H.264 mp4 written frame by frame through an FFmpeg pipe (started at the first frame,
    whose size, rounded down to even, the video keeps)."""

    def __init__(self, path: Path, frame_rate: float, ffmpeg_exe: str | None = None, crf: int = 23):
        self.path, self.frame_rate, self.crf = Path(path), float(frame_rate), crf
        self._exe = ffmpeg_exe
        self._proc = None
        self.size: tuple[int, int] | None = None

    def add(self, rgb: np.ndarray) -> None:
        if self._proc is None:
            from ..frames import ffmpeg_executable

            h, w = rgb.shape[:2]
            self.size = (max(2, w - w % 2), max(2, h - h % 2))
            self._proc = subprocess.Popen(
                [ffmpeg_executable(self._exe), "-hide_banner", "-nostdin", "-loglevel", "error", "-y",
                 "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{self.size[0]}x{self.size[1]}",
                 "-r", f"{self.frame_rate:g}", "-i", "pipe:", "-c:v", "libx264", "-pix_fmt", "yuv420p",
                 "-crf", str(self.crf), "-movflags", "+faststart", str(self.path)],
                stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        w, h = self.size
        same = rgb.shape[0] in (h, h + 1) and rgb.shape[1] in (w, w + 1)     # odd sizes lose a row
        frame = rgb[:h, :w] if same else letterbox(rgb, w, h)
        try:
            self._proc.stdin.write(np.ascontiguousarray(frame).tobytes())
        except BrokenPipeError:
            self.close()

    def abort(self) -> None:
        """Stop FFmpeg without waiting for a finished file (the run failed; its folder goes)."""
        if self._proc is not None:
            proc, self._proc = self._proc, None
            proc.kill()
            proc.wait()

    def close(self) -> None:
        if self._proc is None:
            return
        proc, self._proc = self._proc, None
        try:
            proc.stdin.close()
        except BrokenPipeError:
            pass
        err = proc.stderr.read().decode(errors="replace").strip()
        if proc.wait() != 0:
            raise KneeNavError(f"FFmpeg could not write {self.path}: {(err.splitlines() or ['?'])[-1]}")
