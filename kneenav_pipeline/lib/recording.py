"""RealSense recordings (ROS1 ``.bag`` and ROS2 ``.db3``): metadata and streamed frames.

``open_recording(path)`` reads the static block (device, sensors, streams, camera infos, extrinsics,
depth units) and returns a :class:`Recording` whose ``iter_color()`` / ``iter_depth()`` stream
frames one message at a time (a whole file is never loaded). Handles files written by
librealsense (``.bag`` up to 2.57, ``.db3`` from 2.58), SDK-recorded bags whose depth Image carries
the 4-byte depth-units trailer, and compressed images of the 2.59 recorder. Bad input raises
:class:`RecordingError` with one line naming the file and the problem. See
../shared/reference/realsense-bag.md.
"""

from __future__ import annotations

import functools
import logging
import re
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from .camera import Intrinsics
from .errors import InputError

STREAM_INFO_MSG = "uint32 fps\nstring encoding\nbool is_recommended\n"
COLOR_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True)}
DEPTH_ENCODINGS = {"mono16", "z16"}
_STREAM_RE = re.compile(r"^/device_0/sensor_(\d+)/([A-Za-z]+)_(\d+)/")
log = logging.getLogger(__name__)


class TruncatedRecordingWarning(UserWarning):
    """A recording was cut short; only the frames before the damage are read."""


class RecordingError(InputError):
    """A recording that cannot be read as a RealSense file."""


@dataclass(frozen=True)
class StreamInfo:
    name: str            # "Depth_0", "Color_0", "Infrared_1", "Gyro_0", ...
    kind: str            # "depth", "color", "infrared", "gyro", "accel", ...
    sensor: int
    fps: float
    encoding: str
    width: int = 0
    height: int = 0

    @property
    def base(self) -> str:
        return f"/device_0/sensor_{self.sensor}/{self.name}"


@dataclass(frozen=True)
class Frame:
    frame_number: int
    t_ns: int             # header stamp, ns (device clock)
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
    duration_s: float
    truncated: bool = False                       # True: read up to the damage only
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

    def _messages(self, kind: str):
        conns = self._topics.get(f"{kind}_image", [])
        try:
            for conn, _, raw in self._reader.messages(connections=conns):
                yield conn, raw
        except Exception as e:  # rosbags raises several types on damaged data
            raise RecordingError(f"recording {self.path} is damaged after some frames: {_short(e)}") from None

    def _frames(self, kind: str, decode) -> Iterator[Frame]:
        for i, (conn, raw) in enumerate(self._messages(kind)):
            msg, _ = _deserialize(self._reader, raw, conn.msgtype)
            # ROS1 headers carry the frame number in seq; ROS2 headers have none: use the order.
            number = int(msg.header.seq) if hasattr(msg.header, "seq") else i
            yield Frame(number, _stamp_ns(msg.header), decode(msg, self.path))

    def iter_color(self) -> Iterator[Frame]:
        """Color frames in file order as RGB uint8."""
        return self._frames("color", _decode_color)

    def iter_depth(self) -> Iterator[Frame]:
        """Depth frames in file order as raw uint16 (multiply by ``depth_scale_m`` for metres)."""
        return self._frames("depth", _decode_depth)

    def metadata_table(self):
        """One row per stream: the ``recording`` asset's Parquet table."""
        import pandas as pd

        rows = []
        for s in self.streams:
            intr = self.color if s.kind == "color" else self.depth if s.kind == "depth" else None
            rows.append({"stream": s.name, "kind": s.kind, "sensor": s.sensor, "fps": s.fps, "encoding": s.encoding,
                         "width": s.width, "height": s.height,
                         "frames": self.frame_counts.get(s.kind, 0),
                         "expected_frames": int(round(self.duration_s * s.fps)) + 1 if s.fps else 0,
                         "dropped_frames": max(0, int(round(self.duration_s * s.fps)) + 1 - self.frame_counts.get(s.kind, 0))
                         if s.kind in self.frame_counts else 0,
                         "fx": intr.fx if intr else None, "fy": intr.fy if intr else None,
                         "ppx": intr.ppx if intr else None, "ppy": intr.ppy if intr else None,
                         "distortion_model": intr.model if intr else None,
                         "coeffs": list(intr.coeffs) if intr else None,
                         "T_color_depth": self.T_color_depth.ravel().tolist(),
                         "depth_scale_m": self.depth_scale_m, "duration_s": self.duration_s,
                         "format": self.format, "truncated": self.truncated, "device": self.device.get("Name", ""),
                         "serial": self.device.get("Serial Number", ""), "path": str(self.path)})
        return pd.DataFrame(rows)


def _short(e: Exception) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0][:160]


def _stamp_ns(header) -> int:
    s = header.stamp
    return int(s.sec) * 10**9 + int(s.nanosec)


def _deserialize(reader, raw: bytes, msgtype: str):
    """Deserialize; SDK-recorded depth Images carry a float32 depth-units trailer after ``data``."""
    try:
        return reader.deserialize(raw, msgtype), None
    except Exception:
        if msgtype.endswith("Image") and len(raw) > 4:
            msg = reader.deserialize(raw[:-4], msgtype)
            return msg, struct.unpack("<f", raw[-4:])[0]
        raise


def _decode_color(msg, path: Path) -> np.ndarray:
    import cv2

    if hasattr(msg, "format"):  # CompressedImage
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise RecordingError(f"recording {path}: a compressed color frame cannot be decoded")
        return img[..., ::-1].copy()
    enc = msg.encoding.lower()
    if enc not in COLOR_ENCODINGS:
        raise RecordingError(f"recording {path}: color stream has unknown encoding {msg.encoding!r}")
    ch, bgr = COLOR_ENCODINGS[enc]
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data, np.uint8)
    img = data.reshape(msg.height, msg.step)[:, : msg.width * ch].reshape(msg.height, msg.width, ch)[..., :3]
    if bgr:
        return img[..., ::-1].copy()
    # a packed rgb8 frame is used as is: the message owns a fresh buffer, so no copy is needed
    return img if img.flags.c_contiguous else img.copy()


def _decode_depth(msg, path: Path) -> np.ndarray:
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
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data, np.uint8)
    dt = np.dtype(">u2" if msg.is_bigendian else "<u2")
    return data.reshape(msg.height, msg.step)[:, : msg.width * 2].copy().view(dt).reshape(msg.height, msg.width).astype(np.uint16)


def _kv_string(text: str) -> dict[str, str]:
    out = {}
    for part in text.split(";"):
        if "=" in part:
            k, v = part.split("=", 1)
            out[k.strip()] = v.strip()
    return out


@functools.lru_cache(maxsize=1)
def _typestores():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    ros1.register(get_types_from_msg(STREAM_INFO_MSG, "realsense_msgs/msg/StreamInfo"))
    ros2 = get_typestore(Stores.ROS2_HUMBLE)
    return ros1, ros2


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


def open_recording(path: str | Path) -> Recording:
    """Open a RealSense ``.bag`` or ``.db3``; raises RecordingError on bad input.

    A truncated file whose first part is readable opens with ``truncated=True``: its frames up to
    the damage are read, and a :class:`TruncatedRecordingWarning` gives the count recovered.
    """
    from rosbags.highlevel import AnyReader

    from .salvage import SalvagedBag, SalvagedDb3

    path = Path(path)
    fmt = _sniff(path)
    ros1, ros2 = _typestores()
    try:
        reader = AnyReader([path], default_typestore=ros1 if fmt == "bag" else ros2)
        reader.open()
        truncated = False
    except Exception as e:
        damage = _short(e)
        try:
            reader = SalvagedBag(path, ros1) if fmt == "bag" else SalvagedDb3(path, ros2)
        except Exception:
            raise RecordingError(f"recording {path} is truncated or corrupt: {damage}") from None
        truncated = True
    try:
        rec = _read_static(path, fmt, reader, ros1)
    except RecordingError as e:
        reader.close()
        if truncated:
            raise RecordingError(f"recording {path} is truncated or corrupt ({damage}) and nothing usable "
                                 f"precedes the damage: {str(e).removeprefix(f'recording {path} ')}") from None
        raise
    except Exception:
        reader.close()
        raise
    if truncated:
        rec.truncated = True
        msg = (f"recording {path} is truncated; recovered {rec.frame_counts['color']} color and "
               f"{rec.frame_counts['depth']} depth frames up to the damage")
        log.warning(msg)
        warnings.warn(msg, TruncatedRecordingWarning, stacklevel=2)
    return rec


def _read_static(path: Path, fmt: str, reader, ros1) -> Recording:
    conns = list(reader.connections)
    static_topics = [c for c in conns if not c.topic.endswith(("/image/data", "/image/metadata", "/imu/data"))
                     and "/image/data/" not in c.topic]
    values: dict[str, list] = {}
    try:
        for conn, _, raw in reader.messages(connections=static_topics):
            if conn.msgtype == "realsense_msgs/msg/StreamInfo" and fmt == "bag":
                msg = ros1.deserialize_ros1(raw, conn.msgtype)
            else:
                msg = reader.deserialize(raw, conn.msgtype)
            values.setdefault(conn.topic, []).append(msg)
    except Exception as e:
        raise RecordingError(f"recording {path} is truncated or corrupt in its header block: {_short(e)}") from None

    def text_of(topic: str) -> dict[str, str]:
        msgs = values.get(topic, [])
        out = {}
        for m in msgs:
            if hasattr(m, "key"):
                out[m.key] = m.value
            elif hasattr(m, "data") and isinstance(m.data, str):
                out.update(_kv_string(m.data) or {"value": m.data})
        return out

    streams: dict[str, StreamInfo] = {}
    image_topics: dict[str, list] = {}
    for c in conns:
        m = _STREAM_RE.match(c.topic)
        if not m:
            continue
        sensor, kind, idx = int(m.group(1)), m.group(2).lower(), m.group(3)
        name = f"{m.group(2)}_{idx}"
        if c.topic.endswith(f"{name}/info"):
            msgs = values.get(c.topic, [])
            if msgs and hasattr(msgs[0], "fps"):
                fps, enc = float(msgs[0].fps), msgs[0].encoding
            else:
                kv = text_of(c.topic)
                fps, enc = float(kv.get("fps", 0)), kv.get("encoding", "")
            streams[name] = StreamInfo(name, kind, sensor, fps, enc)
        if "/image/data" in c.topic:
            image_topics.setdefault(kind, []).append(c)
    for kind in ("depth", "color"):
        if not any(s.kind == kind for s in streams.values()) or kind not in image_topics:
            raise RecordingError(f"recording {path} has no {kind} stream")

    def intrinsics_of(s: StreamInfo) -> Intrinsics:
        topics = [f"{s.base}/info/camera_info", f"{s.base}/camera_info", f"{s.base}/image/camera_info"]
        for topic in topics:
            msgs = values.get(topic)
            if msgs and hasattr(msgs[0], "K"):
                ci = msgs[0]
                K, D = np.asarray(ci.K, float), list(np.asarray(ci.D, float))
                return Intrinsics(int(ci.width), int(ci.height), K[0], K[4], K[2], K[5],
                                  ci.distortion_model or "None", tuple((D + [0.0] * 5)[:5]))
            if msgs:
                kv = text_of(topic)
                coeffs = [float(x) for x in kv.get("coeffs", "0,0,0,0,0").split(",")]
                return Intrinsics(int(kv["width"]), int(kv["height"]), float(kv["fx"]), float(kv["fy"]),
                                  float(kv["ppx"]), float(kv["ppy"]), kv.get("model", "None"),
                                  tuple((coeffs + [0.0] * 5)[:5]))
        raise RecordingError(f"recording {path} has no camera_info for stream {s.name}")

    def intrinsics(s: StreamInfo) -> Intrinsics:
        try:
            return intrinsics_of(s)
        except (ValueError, KeyError, IndexError) as e:   # zero focal length, a missing or garbled field
            raise RecordingError(f"recording {path}: stream {s.name} has invalid intrinsics "
                                 f"{_short(e).removeprefix('invalid intrinsics ')}") from None

    depth_s = next(s for s in streams.values() if s.kind == "depth")
    color_s = next(s for s in streams.values() if s.kind == "color")
    depth_i, color_i = intrinsics(depth_s), intrinsics(color_s)
    streams[depth_s.name] = StreamInfo(**{**depth_s.__dict__, "width": depth_i.width, "height": depth_i.height})
    streams[color_s.name] = StreamInfo(**{**color_s.__dict__, "width": color_i.width, "height": color_i.height})

    def extrinsic(s: StreamInfo) -> np.ndarray | None:
        for topic in (f"{s.base}/tf/0", f"{s.base}/tf/ref_0"):
            msgs = values.get(topic)
            if not msgs:
                continue
            m = msgs[0]
            T = np.eye(4)
            if hasattr(m, "translation"):
                from scipy.spatial.transform import Rotation

                q = m.rotation
                T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
                T[:3, 3] = [m.translation.x * 1000, m.translation.y * 1000, m.translation.z * 1000]
            else:
                kv = _kv_string(m.data)
                rot = np.array([float(x) for x in kv["rotation"].split(",")]).reshape(3, 3).T  # column-major
                T[:3, :3] = rot
                T[:3, 3] = np.array([float(x) for x in kv["translation"].split(",")]) * 1000
            return T
        return None

    T_color_ref, T_depth_ref = extrinsic(color_s), extrinsic(depth_s)
    if T_color_ref is None or T_depth_ref is None:
        raise RecordingError(f"recording {path} has no depth-to-color extrinsics (tf)")
    # Each stream's tf maps reference-group points into the stream (librealsense convention,
    # checked against pyrealsense2's get_extrinsics_to).
    T_color_depth = T_color_ref @ np.linalg.inv(T_depth_ref)

    units = values.get(f"/device_0/sensor_{depth_s.sensor}/option/Depth_Units/value")
    if units:
        v = units[0].data
        depth_scale = float(v) if not isinstance(v, str) else float(v.strip())
    else:
        depth_scale = 0.001
    if not 1e-6 < depth_scale < 1.0:
        raise RecordingError(f"recording {path}: implausible depth units {depth_scale} m")

    counts = {k: sum(c.msgcount for c in v) for k, v in image_topics.items()}
    t0, t1 = reader.start_time, reader.end_time
    device = text_of("/device_0/info")
    return Recording(path=path, format=fmt, device=device, streams=list(streams.values()), color=color_i,
                     depth=depth_i, T_color_depth=T_color_depth, depth_scale_m=depth_scale, frame_counts=counts,
                     duration_s=max(0.0, (t1 - t0) / 1e9), _reader=reader,
                     _topics={"color_image": image_topics["color"], "depth_image": image_topics["depth"]})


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
