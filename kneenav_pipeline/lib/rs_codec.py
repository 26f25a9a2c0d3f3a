"""RealSense message codecs: the typestores, librealsense's Image trailer, pixel decoding and the
``key=value;...`` payloads of ``.db3`` files.

Message-level facts come from librealsense's reader (``src/media/ros/ros_reader.cpp``,
``src/media/ros2/ros2_reader.cpp``; see ../shared/reference/realsense-bag.md):

- librealsense's own Image header calls ``frame_id`` "version"; when it is ``"1"``, one float32
  ``depth_units`` (metres, 0.0 on color frames) follows the pixel data, which generic ROS readers
  refuse as a size mismatch.
- encodings: ``mono16``/``z16`` are depth (Z16); ``16UC1`` is Y16, not depth; ``yuv422`` is UYVY;
  other names are rs2 format names (``YUYV``, ``RGB8``, ...).
- ``.db3`` frame metadata is one String per frame on ``<stream>/image/metadata``:
  ``Frame number=N;timestamp_domain=...;system_time=<ms>;timestamp=<ms>;[depth_units=<m>;]...``.
"""

from __future__ import annotations

import functools
import struct
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from .errors import InputError

STREAM_INFO_MSG = "uint32 fps\nstring encoding\nbool is_recommended\n"
# encoding -> (bytes per pixel, channel order); lower-case, as rs2 format names are matched
COLOR_ENCODINGS = {"rgb8": (3, "rgb"), "bgr8": (3, "bgr"), "rgba8": (4, "rgb"), "bgra8": (4, "bgr"),
                   "yuyv": (2, "yuyv"), "uyvy": (2, "uyvy"), "yuv422": (2, "uyvy")}
DEPTH_ENCODINGS = {"mono16", "z16"}


class RecordingError(InputError):
    """A recording that cannot be read as a RealSense file."""


@functools.lru_cache(maxsize=1)
def typestores():
    """(ROS1 Noetic, ROS2 Humble) rosbags typestores, the ROS1 one with realsense_msgs/StreamInfo."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    ros1.register(get_types_from_msg(STREAM_INFO_MSG, "realsense_msgs/msg/StreamInfo"))
    ros2 = get_typestore(Stores.ROS2_HUMBLE)
    return ros1, ros2


def short_error(e: Exception) -> str:
    """The first line of an exception's text (at most 160 characters)."""
    return (str(e).splitlines() or [type(e).__name__])[0][:160]


def stamp_ns(header) -> int:
    """A ROS header stamp in integer nanoseconds."""
    s = header.stamp
    return int(s.sec) * 10**9 + int(s.nanosec)


def deserialize_image(reader, raw: bytes, msgtype: str):
    """(message, depth units in m or None). SDK-recorded Images whose header version is "1" carry
    a float32 depth-units trailer after ``data``; anything else deserializes as it is."""
    try:
        return reader.deserialize(raw, msgtype), None
    except Exception:
        if msgtype.endswith("Image") and len(raw) > 4:
            msg = reader.deserialize(raw[:-4], msgtype)
            return msg, struct.unpack("<f", raw[-4:])[0]
        raise


def kv_string(text: str) -> dict[str, str]:
    """``"a=1;b=x"`` -> {"a": "1", "b": "x"} (the payload of ``.db3`` info, options, metadata)."""
    out = {}
    for part in text.split(";"):
        if "=" in part:
            k, v = part.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def ms_text_to_ns(text: str) -> int:
    """A timestamp in milliseconds as librealsense prints it (``"360815.089000"``) in integer ns,
    exactly (decimal arithmetic: no float rounding on large wall-clock values)."""
    try:
        return int((Decimal(text.strip()) * 1_000_000).to_integral_value())
    except InvalidOperation:
        raise ValueError(f"not a timestamp in ms: {text!r}") from None


def _rows(msg, bytes_per_pixel: int, path: Path) -> np.ndarray:
    """(height, width * bytes_per_pixel) uint8 view of an Image's pixel rows (``step`` bytes apart)."""
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data, np.uint8)
    if msg.step < msg.width * bytes_per_pixel or data.size < msg.height * msg.step:
        raise RecordingError(f"recording {path}: a {msg.encoding} frame does not hold its pixels (step {msg.step} "
                             f"< {msg.width} px x {bytes_per_pixel} bytes, or {data.size} bytes for {msg.height} rows)")
    return data[: msg.height * msg.step].reshape(msg.height, msg.step)[:, : msg.width * bytes_per_pixel]


def decode_color(msg, path: Path) -> np.ndarray:
    """A color Image or CompressedImage message -> (H, W, 3) uint8 RGB."""
    import cv2

    if hasattr(msg, "format"):  # CompressedImage
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise RecordingError(f"recording {path}: a compressed color frame cannot be decoded")
        return img[..., ::-1].copy()
    enc = msg.encoding.lower()
    if enc not in COLOR_ENCODINGS:
        raise RecordingError(f"recording {path}: color stream has unknown encoding {msg.encoding!r}")
    bpp, order = COLOR_ENCODINGS[enc]
    rows = _rows(msg, bpp, path)
    if order in ("yuyv", "uyvy"):
        code = cv2.COLOR_YUV2RGB_YUYV if order == "yuyv" else cv2.COLOR_YUV2RGB_UYVY
        return cv2.cvtColor(np.ascontiguousarray(rows).reshape(msg.height, msg.width, 2), code)
    img = rows.reshape(msg.height, msg.width, bpp)[..., :3]
    if order == "bgr":
        return img[..., ::-1].copy()
    # a packed rgb8 frame is used as is: the message owns a fresh buffer, so no copy is needed
    return img if img.flags.c_contiguous else img.copy()


def decode_depth(msg, path: Path) -> np.ndarray:
    """A depth Image (Z16) or compressedDepth message -> (H, W) uint16 raw depth units."""
    import cv2

    if hasattr(msg, "format"):  # compressedDepth: 12-byte config header, then a 16-bit PNG
        buf = np.frombuffer(bytes(msg.data), np.uint8)
        png = buf[12:] if "compresseddepth" in msg.format.lower() else buf
        img = cv2.imdecode(png, cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16:
            raise RecordingError(f"recording {path}: a compressed depth frame cannot be decoded")
        return img
    if msg.encoding.lower() not in DEPTH_ENCODINGS:
        raise RecordingError(f"recording {path}: depth stream has unknown encoding {msg.encoding!r}")
    dt = np.dtype(">u2" if msg.is_bigendian else "<u2")
    rows = _rows(msg, 2, path)
    return rows.copy().view(dt).reshape(msg.height, msg.width).astype(np.uint16)
