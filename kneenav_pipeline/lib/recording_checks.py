"""What the ``recording`` and ``frames`` asset checks test, as plain functions of their tables.

``required_stream_problems`` (ERROR: the pipeline cannot use the recording) and
``completeness_problems`` (WARN: usable, but something is missing or assumed) take the
``recording`` asset's table (``Recording.metadata_table()``, one row per stream) and return one
short sentence per problem, empty when none.
"""

from __future__ import annotations

import math

import numpy as np

MAX_DURATION_S = 24 * 3600.0        # a surgery is hours; a longer span is a clock error
MIN_FRAME_SHARE = 0.01              # fewer frames than 1 % of span x fps: a clock error, not drops
MAX_DROPPED_SHARE = 0.05            # the completeness warning's limit per video stream
DEPTH_SCALE_RANGE_M = (1e-5, 0.01)  # 10 um (D405 fine setting) to 1 cm per depth unit


def required_stream_problems(table) -> list[str]:
    """Missing color/depth, missing intrinsics or frames, an implausible depth scale, duration or
    frame count (expected frames from each stream's own first-to-last frame span and fps)."""
    kinds = set(table["kind"])
    problems = [f"no {k} stream" for k in ("color", "depth") if k not in kinds]
    video = table[table["kind"].isin(["color", "depth"])]
    if (video["width"] <= 0).any() or video["fx"].isna().any():
        problems.append("a video stream has no intrinsics")
    if (video["frames"] <= 0).any():
        problems.append("a video stream has no frames")
    scale = float(table["depth_scale_m"].iloc[0]) if len(table) else 0.0
    lo, hi = DEPTH_SCALE_RANGE_M
    if not lo <= scale <= hi:
        problems.append(f"depth scale {scale:g} m is implausible (expected {lo:g}-{hi:g} m)")
    duration = float(table["duration_s"].iloc[0]) if len(table) else float("nan")
    if not (math.isfinite(duration) and 0.0 <= duration <= MAX_DURATION_S):
        problems.append(f"duration {duration:.6g} s (first to last frame) is implausible")
    for r in video.itertuples():
        if r.frames > 0 and r.expected_frames > r.frames / MIN_FRAME_SHARE:
            problems.append(f"{r.stream}: {r.frames} frames where its span of {r.span_s:.6g} s at {r.fps:g} fps "
                            f"expects {r.expected_frames}: its timestamps are implausible")
    return problems


def completeness_problems(table) -> list[str]:
    """Depth units not declared by the file, more than 5 % of a video stream's frames dropped,
    a recording cut off before its end."""
    problems = []
    source = str(table["depth_scale_source"].iloc[0]) if len(table) else ""
    if not source or source.startswith("assumed"):
        problems.append(f"depth scale {source or 'of unknown source'}")
    video = table[table["kind"].isin(["color", "depth"])]
    for r in video.itertuples():
        if r.expected_frames > 0 and r.dropped_frames > MAX_DROPPED_SHARE * r.expected_frames:
            problems.append(f"{r.stream}: {r.dropped_frames} of {r.expected_frames} frames dropped "
                            f"({100 * r.dropped_frames / r.expected_frames:.0f} %)")
    if len(table) and bool(table["truncated"].iloc[0]):
        problems.append("the recording is truncated: only the frames before the damage are read")
    return problems


def expected_output_frames(color_t_ns: np.ndarray, src_fps: float, out_fps: float) -> float:
    """Frames FFmpeg's fps filter emits for kept color frames at ``color_t_ns`` (ns): the
    recording lasts their span plus one source period, times the output rate."""
    t = np.asarray(color_t_ns, dtype=np.int64)
    span_s = float(t[-1] - t[0]) / 1e9 if t.size else 0.0
    return (span_s + 1.0 / src_fps) * out_fps
