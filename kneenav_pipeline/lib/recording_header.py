"""The static block of a RealSense recording: device and sensor info, streams, camera infos,
extrinsics, options (the depth units), frame counts and each stream's first-to-last frame span.

Topic layout as librealsense writes and reads it (``src/media/ros/ros_file_format.h``,
``ros_reader.cpp``; ``.db3``: ``src/media/ros2/``): ROS1 messages in a ``.bag``, ``key=value;``
Strings in a ``.db3``; extrinsics ``<stream>/tf/<group>`` (``tf/ref_<group>``) map the group's
reference stream into the stream; options ``/device_0/sensor_<i>/option/<Name>/value`` with the
name spelled with spaces (older SDKs) or underscores (newer), or ``/property`` KeyValues (v2).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import Intrinsics
from .rs_codec import RecordingError, kv_string, short_error, typestores

_STREAM_RE = re.compile(r"^/device_0/sensor_(\d+)/([A-Za-z]+)_(\d+)/")
_OPTION_RE = re.compile(r"^/device_0/sensor_(\d+)/option/(.+)/value$")
ASSUMED_DEPTH_SCALE_M = 0.001     # the D400 default; librealsense's ROS1 player would take 0.01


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


def _time_span(reader, conns) -> tuple[int, int] | None:
    """First and last bag time (ns) of the messages on ``conns``; from the index where the
    reader has one (no message data is read), else by reading those messages."""
    if not conns:
        return None
    if hasattr(reader, "time_span"):                     # the salvage readers
        return reader.time_span(conns)
    inner = getattr(reader, "readers", [])
    indexes = getattr(inner[0], "indexes", None) if len(inner) == 1 else None
    if indexes is not None:                              # rosbags' ROS1 reader
        times = [i.time for c in conns for i in indexes.get(c.id, ())]
    else:
        times = [t for _, t, _ in reader.messages(connections=conns)]
    return (min(times), max(times)) if times else None


def _option_value(values: dict, sensor: int, name: str) -> tuple[float, str] | None:
    """An option of ``sensor`` in any spelling librealsense reads (``Depth Units``, ``Depth_Units``;
    the last value, as its player keeps), or a v2 ``property``; (value, source) or None."""
    want = name.replace("_", " ").lower()
    for topic, msgs in values.items():
        m = _OPTION_RE.match(topic)
        if m and int(m.group(1)) == sensor and m.group(2).replace("_", " ").lower() == want and msgs:
            v = msgs[-1].data
            return float(v.strip() if isinstance(v, str) else v), f"option {m.group(2)!r}"
    for kv in values.get(f"/device_0/sensor_{sensor}/property", []):
        if getattr(kv, "key", "").replace("_", " ").lower() == want:
            return float(kv.value), f"property {kv.key!r}"
    return None


def read_header(path: Path, fmt: str, reader) -> dict:
    """The static block of an open recording (``reader``: rosbags' AnyReader or a salvage reader)
    as the keyword arguments of ``recording.Recording`` (all but path, format and the reader)."""
    ros1 = typestores()[0]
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
        raise RecordingError(f"recording {path} is truncated or corrupt in its header block: {short_error(e)}") from None

    def text_of(topic: str) -> dict[str, str]:
        msgs = values.get(topic, [])
        out = {}
        for m in msgs:
            if hasattr(m, "key"):
                out[m.key] = m.value
            elif hasattr(m, "data") and isinstance(m.data, str):
                out.update(kv_string(m.data) or {"value": m.data})
        return out

    streams: dict[str, StreamInfo] = {}
    image_topics: dict[str, list] = {}
    metadata_topics: dict[str, list] = {}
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
        elif c.topic.endswith("/image/metadata") and fmt == "db3":
            metadata_topics.setdefault(kind, []).append(c)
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
                                 f"{short_error(e).removeprefix('invalid intrinsics ')}") from None

    depth_s = next(s for s in streams.values() if s.kind == "depth")
    color_s = next(s for s in streams.values() if s.kind == "color")
    depth_i, color_i = intrinsics(depth_s), intrinsics(color_s)
    streams[depth_s.name] = StreamInfo(**{**depth_s.__dict__, "width": depth_i.width, "height": depth_i.height})
    streams[color_s.name] = StreamInfo(**{**color_s.__dict__, "width": color_i.width, "height": color_i.height})

    def extrinsics(s: StreamInfo) -> dict[str, np.ndarray]:
        """Reference group -> T_stream_ref (4x4, mm): ``<stream>/tf/<group>`` (``tf/ref_<group>`` in .db3)."""
        out = {}
        for topic, msgs in values.items():
            if not topic.startswith(f"{s.base}/tf/") or not msgs:
                continue
            group = topic.rsplit("/", 1)[1].removeprefix("ref_")
            m = msgs[0]
            T = np.eye(4)
            if hasattr(m, "translation"):
                from scipy.spatial.transform import Rotation

                q = m.rotation
                T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
                T[:3, 3] = [m.translation.x * 1000, m.translation.y * 1000, m.translation.z * 1000]
            else:
                kv = kv_string(m.data)
                rot = np.array([float(x) for x in kv["rotation"].split(",")]).reshape(3, 3).T  # column-major
                T[:3, :3] = rot
                T[:3, 3] = np.array([float(x) for x in kv["translation"].split(",")]) * 1000
            out[group] = T
        return out

    color_tf, depth_tf = extrinsics(color_s), extrinsics(depth_s)
    common = sorted(set(color_tf) & set(depth_tf))
    if not common:
        raise RecordingError(f"recording {path} has no depth-to-color extrinsics (tf)")
    # Each stream's tf maps reference-group points into the stream (librealsense convention,
    # checked against pyrealsense2's get_extrinsics_to).
    T_color_depth = color_tf[common[0]] @ np.linalg.inv(depth_tf[common[0]])

    depth_scale, scale_source = _option_value(values, depth_s.sensor, "Depth Units") or (ASSUMED_DEPTH_SCALE_M, "")
    if not 1e-6 < depth_scale < 1.0:
        raise RecordingError(f"recording {path}: implausible depth units {depth_scale} m")

    baseline = _option_value(values, depth_s.sensor, "Stereo Baseline")
    version = values.get("/file_version") or values.get("/FILE_VERSION")
    counts = {k: sum(c.msgcount for c in v) for k, v in image_topics.items()}
    spans_ns = {k: _time_span(reader, metadata_topics.get(k) or image_topics[k]) for k in ("color", "depth")}
    spans_ns = {k: v for k, v in spans_ns.items() if v is not None}
    duration_ns = (max(b for _, b in spans_ns.values()) - min(a for a, _ in spans_ns.values())) if spans_ns else 0
    device = text_of("/device_0/info")
    return dict(device=device, streams=list(streams.values()), color=color_i, depth=depth_i,
                T_color_depth=T_color_depth, depth_scale_m=depth_scale, frame_counts=counts,
                duration_s=duration_ns / 1e9, depth_scale_source=scale_source,
                file_version=int(version[0].data) if version else None,
                stereo_baseline_mm=baseline[0] if baseline else None,
                stream_spans_s={k: (b - a) / 1e9 for k, (a, b) in spans_ns.items()},
                _topics={"color_image": image_topics["color"], "depth_image": image_topics["depth"],
                         "color_metadata": metadata_topics.get("color", []),
                         "depth_metadata": metadata_topics.get("depth", [])})
