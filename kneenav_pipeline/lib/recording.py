"""RealSense recordings (ROS1 ``.bag`` and ROS2 ``.db3``): metadata and streamed frames.

``open_recording(path)`` reads the static block (device, sensors, streams, camera infos, extrinsics,
depth units) and returns a :class:`Recording` whose ``iter_color()`` / ``iter_depth()`` stream
frames one message at a time (a whole file is never loaded). It reads what librealsense's own
player reads (``src/media/ros/ros_reader.cpp``, ``src/media/ros2/ros2_reader.cpp``):

- frame number and timestamp: ``header.seq`` and ``header.stamp`` in a ``.bag``; the per-frame
  metadata String (``Frame number=``, ``timestamp=`` in ms) in a ``.db3``, whose headers carry the
  file's clock. One recording gives the same numbers and camera timestamps in both formats.
- depth units: the depth sensor's ``Depth Units`` option in either spelling (``Depth Units`` from
  older SDKs, ``Depth_Units`` from newer ones, a v2 ``property``), else the first depth frame's own
  units (the SDK's Image trailer, or ``depth_units=`` of the ``.db3`` metadata); a file with none
  is read as 0.001 m with a :class:`RecordingWarning` and ``depth_scale_source`` says so.
- duration: first to last frame (bag time of the image messages), as pyrealsense2's
  ``playback.get_duration()``; static messages at 1 ns do not count.

Bad input raises :class:`RecordingError` with one line naming the file and the problem. See
../shared/reference/realsense-bag.md.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from .camera import Intrinsics
from .errors import InputError
from .recording_header import ASSUMED_DEPTH_SCALE_M, StreamInfo, read_header
from .rs_codec import (RecordingError, decode_color, decode_depth, deserialize_image, kv_string, ms_text_to_ns,
                       short_error, stamp_ns, typestores)

__all__ = ["Frame", "Recording", "RecordingError", "RecordingWarning", "StreamInfo", "TruncatedRecordingWarning",
           "open_recording", "recording_geometry", "stream_intrinsics"]

log = logging.getLogger(__name__)


class RecordingWarning(UserWarning):
    """A recording that is read, but with something assumed or missing."""


class TruncatedRecordingWarning(RecordingWarning):
    """A recording was cut short; only the frames before the damage are read."""


@dataclass(frozen=True)
class Frame:
    frame_number: int     # the camera's frame counter
    t_ns: int             # the camera's frame timestamp, ns (its timestamp domain's clock)
    pixels: np.ndarray    # (H,W,3) uint8 RGB for color, (H,W) uint16 raw units for depth


@dataclass
class Recording:
    """Metadata of one recording plus streaming frame iterators. Use as a context manager."""

    path: Path
    format: str                                   # "bag" | "db3"
    device: dict[str, str]
    streams: list[StreamInfo]
    color: Intrinsics
    depth: Intrinsics
    T_color_depth: np.ndarray                     # depth-camera points -> color camera, mm
    depth_scale_m: float                          # metres per raw depth unit
    frame_counts: dict[str, int]
    duration_s: float                             # first to last frame of the video streams
    truncated: bool = False                       # True: read up to the damage only
    depth_scale_source: str = ""                  # where depth_scale_m comes from
    file_version: int | None = None               # /file_version (librealsense writes 2-4)
    stereo_baseline_mm: float | None = None       # the depth sensor's Stereo Baseline option
    stream_spans_s: dict[str, float] = field(default_factory=dict)   # per kind: first to last frame
    _reader: object = field(repr=False, default=None)
    _topics: dict = field(repr=False, default_factory=dict)

    def stream(self, kind: str) -> StreamInfo:
        return next(s for s in self.streams if s.kind == kind)

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _messages(self, conns):
        try:
            yield from self._reader.messages(connections=conns)
        except Exception as e:  # rosbags raises several types on damaged data
            raise RecordingError(f"recording {self.path} is damaged after some frames: {short_error(e)}") from None

    def _frame_messages(self, kind: str):
        """(connection, raw image, metadata dict or None) per frame of ``kind``, in file order. A
        ``.db3`` frame's metadata String is the one at the frame's bag time on its stream's
        metadata topic (librealsense writes it right after the image)."""
        data, meta = self._topics[f"{kind}_image"], self._topics.get(f"{kind}_metadata", [])
        if not meta:
            for conn, _, raw in self._messages(data):
                yield conn, raw, None
            return
        meta_topics = {c.topic for c in meta}
        pending, early = None, {}            # an image waiting for its metadata; metadata before its image
        for conn, t, raw in self._messages(data + meta):
            if conn.topic in meta_topics:
                kv = kv_string(self._reader.deserialize(raw, conn.msgtype).data)
                if pending is not None and pending[0] == t:
                    yield pending[1], pending[2], kv
                    pending = None
                else:
                    early = {t: kv}
                continue
            if pending is not None:
                yield pending[1], pending[2], early.pop(pending[0], None)
            pending = None
            if t in early:
                yield conn, raw, early.pop(t)
            else:
                pending = (t, conn, raw)
        if pending is not None:
            yield pending[1], pending[2], early.pop(pending[0], None)

    def _frames(self, kind: str, decode) -> Iterator[Frame]:
        for i, (conn, raw, meta) in enumerate(self._frame_messages(kind)):
            msg, _ = deserialize_image(self._reader, raw, conn.msgtype)
            if meta is not None and "Frame number" in meta and "timestamp" in meta:
                try:
                    number, t_ns = int(meta["Frame number"]), ms_text_to_ns(meta["timestamp"])
                except ValueError as e:
                    raise RecordingError(f"recording {self.path}: garbled {kind} frame metadata: {e}") from None
            elif hasattr(msg.header, "seq"):
                number, t_ns = int(msg.header.seq), stamp_ns(msg.header)
            else:                               # a .db3 without metadata: the order and the header
                number, t_ns = i, stamp_ns(msg.header)
            yield Frame(number, t_ns, decode(msg, self.path))

    def iter_color(self) -> Iterator[Frame]:
        """Color frames in file order as RGB uint8."""
        return self._frames("color", decode_color)

    def iter_depth(self) -> Iterator[Frame]:
        """Depth frames in file order as raw uint16 (multiply by ``depth_scale_m`` for metres)."""
        return self._frames("depth", decode_depth)

    def first_depth_frame_units(self) -> float | None:
        """Depth units (m) the first depth frame carries (SDK Image trailer, ``.db3`` metadata)."""
        for conn, raw, meta in self._frame_messages("depth"):
            if meta is not None:
                v = meta.get("depth_units")
                return float(v) if v and float(v) > 0 else None
            _, units = deserialize_image(self._reader, raw, conn.msgtype)
            return float(units) if units else None
        return None

    def metadata_table(self):
        """One row per stream: the ``recording`` asset's Parquet table. ``expected_frames`` and
        ``dropped_frames`` come from each stream's own first-to-last frame span and fps."""
        import pandas as pd

        rows = []
        for s in self.streams:
            intr = self.color if s.kind == "color" else self.depth if s.kind == "depth" else None
            frames = self.frame_counts.get(s.kind, 0)
            span = self.stream_spans_s.get(s.kind)
            expected = int(round(span * s.fps)) + 1 if (s.fps and span is not None and frames) else frames
            rows.append({"stream": s.name, "kind": s.kind, "sensor": s.sensor, "fps": s.fps, "encoding": s.encoding,
                         "width": s.width, "height": s.height, "frames": frames,
                         "span_s": span, "expected_frames": expected, "dropped_frames": max(0, expected - frames),
                         "fx": intr.fx if intr else None, "fy": intr.fy if intr else None,
                         "ppx": intr.ppx if intr else None, "ppy": intr.ppy if intr else None,
                         "distortion_model": intr.model if intr else None,
                         "coeffs": list(intr.coeffs) if intr else None,
                         "T_color_depth": self.T_color_depth.ravel().tolist(),
                         "depth_scale_m": self.depth_scale_m, "depth_scale_source": self.depth_scale_source,
                         "stereo_baseline_mm": self.stereo_baseline_mm,
                         "duration_s": self.duration_s, "file_version": self.file_version,
                         "format": self.format, "truncated": self.truncated, "device": self.device.get("Name", ""),
                         "serial": self.device.get("Serial Number", ""), "path": str(self.path)})
        return pd.DataFrame(rows)


def _sniff(path: Path) -> str:
    if path.is_dir():
        raise RecordingError(f"recording {path} is a folder, not a .bag or .db3 file")
    if not path.is_file():
        raise RecordingError(f"recording {path} does not exist")
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(b"#ROSBAG V2.0"):
        return "bag"
    if head.startswith(b"SQLite format 3\0"):
        return "db3"
    raise RecordingError(f"recording {path} is not a RealSense .bag or .db3 file")


def _open_reader(path: Path, fmt: str):
    """(reader, truncated, damage text): rosbags' AnyReader, else a salvage reader of the part
    before the damage. Every file handle is closed on every failure."""
    from rosbags.highlevel import AnyReader

    from .salvage import SalvagedBag, SalvagedDb3

    ros1, ros2 = typestores()
    reader = AnyReader([path], default_typestore=ros1 if fmt == "bag" else ros2)
    try:
        reader.open()
        return reader, False, ""
    except Exception as e:
        damage = short_error(e)
        for inner in getattr(reader, "readers", []):      # AnyReader leaves them open when open() fails
            try:
                inner.close()
            except Exception:
                pass
    try:
        return (SalvagedBag(path, ros1) if fmt == "bag" else SalvagedDb3(path, ros2)), True, damage
    except Exception:
        raise RecordingError(f"recording {path} is truncated or corrupt: {damage}") from None


def open_recording(path: str | Path) -> Recording:
    """Open a RealSense ``.bag`` or ``.db3``; raises RecordingError on bad input.

    A truncated file whose first part is readable opens with ``truncated=True``: its frames up to
    the damage are read, and a :class:`TruncatedRecordingWarning` gives the count recovered.
    """
    path = Path(path)
    fmt = _sniff(path)
    reader, truncated, damage = _open_reader(path, fmt)
    try:
        rec = Recording(path=path, format=fmt, **read_header(path, fmt, reader), _reader=reader)
        if not rec.depth_scale_source:
            _depth_scale_from_frames(rec)
    except RecordingError as e:
        reader.close()
        if truncated:
            raise RecordingError(f"recording {path} is truncated or corrupt ({damage}) and nothing usable "
                                 f"precedes the damage: {str(e).removeprefix(f'recording {path} ')}") from None
        raise
    except BaseException:
        reader.close()
        raise
    if truncated:
        rec.truncated = True
        msg = (f"recording {path} is truncated; recovered {rec.frame_counts['color']} color and "
               f"{rec.frame_counts['depth']} depth frames up to the damage")
        log.warning(msg)
        warnings.warn(msg, TruncatedRecordingWarning, stacklevel=2)
    return rec


def _depth_scale_from_frames(rec: Recording) -> None:
    """No Depth Units option: the first depth frame's own units, else the D400 default, said loudly."""
    units = rec.first_depth_frame_units()
    if units is not None and 1e-6 < units < 1.0:
        rec.depth_scale_m, rec.depth_scale_source = units, "first depth frame"
        return
    rec.depth_scale_m = ASSUMED_DEPTH_SCALE_M
    rec.depth_scale_source = f"assumed {ASSUMED_DEPTH_SCALE_M:g} m (no Depth Units in the file)"
    msg = (f"recording {rec.path} declares no depth units (no Depth Units option, none on its frames): "
           f"assuming {ASSUMED_DEPTH_SCALE_M:g} m, the D400 default; check the distances")
    log.warning(msg)
    warnings.warn(msg, RecordingWarning, stacklevel=3)


def stream_intrinsics(metadata: "pd.DataFrame", kind: str) -> Intrinsics:  # noqa: F821
    """Intrinsics of the ``kind`` stream ("color" | "depth") from a ``recording`` asset table."""
    rows = metadata[metadata["kind"] == kind]
    if rows.empty:
        raise InputError(f"the recording table has no {kind} stream")
    r = rows.iloc[0]
    return Intrinsics(int(r["width"]), int(r["height"]), float(r["fx"]), float(r["fy"]), float(r["ppx"]),
                      float(r["ppy"]), str(r["distortion_model"]), tuple(float(c) for c in r["coeffs"]))


def recording_geometry(metadata: "pd.DataFrame"):  # noqa: F821
    """(depth Intrinsics, color Intrinsics, T_color_depth 4x4 mm, depth scale m) from a
    ``recording`` asset table."""
    row = metadata.iloc[0]
    return (stream_intrinsics(metadata, "depth"), stream_intrinsics(metadata, "color"),
            np.asarray(row["T_color_depth"], float).reshape(4, 4), float(row["depth_scale_m"]))
