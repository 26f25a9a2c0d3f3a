"""Writers of RealSense recordings: ROS1 ``.bag`` in the librealsense layout, and ROS2 ``.db3``.

The layout follows librealsense ``src/media/ros/ros_file_format.h`` (see
../shared/reference/realsense-bag.md): static messages (file version, device/sensor/stream infos,
camera infos, extrinsics, options) at bag time 1 ns, then image and metadata messages per frame.
Bags are written uncompressed (librealsense cannot read rosbags' LZ4/BZ2 chunks). ``.db3`` files
are converted from a bag by librealsense's own converter (``rs.context().convert_bag_to_db3``), so
their layout is exactly what librealsense 2.58+ records and plays.
"""

from __future__ import annotations

import shutil
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..lib.atomic import atomic_path
from ..lib.camera import Intrinsics
from ..lib.rs_codec import typestores

STATIC_TIME_NS = 1  # librealsense TIME_MIN: static messages at 0 ns are dropped
FIRST_FRAME_NS = 10_000_000  # frames start 10 ms after the static block
EPOCH_S = 1_700_000_000  # system_time metadata: a fixed wall-clock base, so files are reproducible
# Frame timestamps on the camera's hardware clock (ms since the device booted), as a D435 records
# by default (the real D435 file in ../shared/data: "Hardware Clock", 360.7 s).
DEVICE_CLOCK_START_NS = 360_000_000_000


@dataclass(frozen=True)
class DeviceInfo:
    name: str = "Intel RealSense D435"
    serial: str = "000000000000"
    firmware: str = "5.16.0.1"
    product_id: str = "0B07"
    product_line: str = "D400"
    physical_port: str = "/dev/video0"


def _rotation_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(x), float(y), float(z), float(w)


class RealSenseBagWriter:
    """Streaming writer of a librealsense ROS1 bag with one depth and one color stream.

    ``T_color_depth`` (4x4, mm) maps depth-camera points into the color camera frame; the file
    stores it as librealsense extrinsics (metres). Use as a context manager; the file appears at
    ``path`` only when the writer closes without error (atomic).
    """

    def __init__(self, path: str | Path, *, depth: Intrinsics, color: Intrinsics, fps: int,
                 T_color_depth: np.ndarray, depth_scale: float = 0.001, sdk_trailer: bool = False,
                 device: DeviceInfo = DeviceInfo(), file_version: int = 3, baseline_mm: float | None = None):
        self.path = Path(path)
        self.depth, self.color, self.fps = depth, color, int(fps)
        self.T_color_depth = np.asarray(T_color_depth, dtype=np.float64)
        self.depth_scale = float(depth_scale)
        self.sdk_trailer = sdk_trailer
        self.device = device
        self.file_version = file_version
        self.baseline_mm = baseline_mm
        self._atomic = None
        self._writer = None
        self._conns: dict[str, object] = {}
        self._ts = typestores()[0]

    # -- plumbing
    def _conn(self, topic: str, msgtype: str):
        if topic not in self._conns:
            self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self._ts)
        return self._conns[topic]

    def _write(self, topic: str, msgtype: str, msg, t_ns: int, trailer: bytes = b""):
        raw = self._ts.serialize_ros1(msg, msgtype)
        self._writer.write(self._conn(topic, msgtype), t_ns, bytes(raw) + trailer)

    def _stamp(self, t_ns: int):
        Time = self._ts.types["builtin_interfaces/msg/Time"]
        total = DEVICE_CLOCK_START_NS + t_ns
        return Time(sec=total // 10**9, nanosec=total % 10**9)

    def _kv(self, topic: str, key: str, value: str, t_ns: int = STATIC_TIME_NS):
        KeyValue = self._ts.types["diagnostic_msgs/msg/KeyValue"]
        self._write(topic, "diagnostic_msgs/msg/KeyValue", KeyValue(key=key, value=value), t_ns)

    # -- static block
    def _write_static(self):
        T = self._ts.types
        self._write("/file_version", "std_msgs/msg/UInt32", T["std_msgs/msg/UInt32"](data=self.file_version),
                    STATIC_TIME_NS)
        d = self.device
        for k, v in [("Name", d.name), ("Serial Number", d.serial), ("Firmware Version", d.firmware),
                     ("Physical Port", d.physical_port), ("Product Id", d.product_id),
                     ("Product Line", d.product_line)]:
            self._kv("/device_0/info", k, v)
        streams = [(0, "Stereo Module", "Depth_0", self.depth, "mono16", np.eye(4)),
                   (1, "RGB Camera", "Color_0", self.color, "rgb8", self.T_color_depth)]
        for sensor, name, stream, intr, encoding, T_stream_ref in streams:
            base = f"/device_0/sensor_{sensor}"
            self._kv(f"{base}/info", "Name", name)
            info = T["realsense_msgs/msg/StreamInfo"](fps=self.fps, encoding=encoding, is_recommended=True)
            self._write(f"{base}/{stream}/info", "realsense_msgs/msg/StreamInfo", info, STATIC_TIME_NS)
            self._write(f"{base}/{stream}/info/camera_info", "sensor_msgs/msg/CameraInfo",
                        self._camera_info(intr), STATIC_TIME_NS)
            self._write(f"{base}/{stream}/tf/0", "geometry_msgs/msg/Transform",
                        self._extrinsics(T_stream_ref), STATIC_TIME_NS)
        # Depth_Units at exactly 1 ns, else librealsense silently takes 0.01.
        self._option(0, "Depth_Units", self.depth_scale, "Number of meters represented by a single depth unit")
        self._option(0, "Emitter_Enabled", 1.0, "Emitter select, 0-disable all emitters, 1-enable laser")
        if self.baseline_mm:
            self._option(0, "Stereo_Baseline", self.baseline_mm, "Distance in mm between the stereo imagers")
        self._option(1, "Exposure", 156.0, "Controls exposure time of color camera")

    def _option(self, sensor: int, name: str, value: float, description: str):
        T = self._ts.types
        base = f"/device_0/sensor_{sensor}/option/{name}"
        self._write(f"{base}/value", "std_msgs/msg/Float32", T["std_msgs/msg/Float32"](data=float(value)),
                    STATIC_TIME_NS)
        self._write(f"{base}/description", "std_msgs/msg/String", T["std_msgs/msg/String"](data=description),
                    STATIC_TIME_NS)

    def _camera_info(self, intr: Intrinsics):
        T = self._ts.types
        K = np.array([intr.fx, 0, intr.ppx, 0, intr.fy, intr.ppy, 0, 0, 1], dtype=np.float64)
        P = np.array([intr.fx, 0, intr.ppx, 0, 0, intr.fy, intr.ppy, 0, 0, 0, 1, 0], dtype=np.float64)
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return T["sensor_msgs/msg/CameraInfo"](
            header=self._header(0, 0), height=intr.height, width=intr.width, distortion_model=intr.model,
            D=np.array(intr.coeffs, dtype=np.float64), K=K, R=np.eye(3).ravel(), P=P,
            binning_x=0, binning_y=0, roi=roi)

    def _extrinsics(self, T_stream_ref: np.ndarray):
        # librealsense stores, per stream, the transform from the stream to its reference group
        # (here the depth stream), in metres.
        T = self._ts.types
        t = T_stream_ref[:3, 3] / 1000.0
        qx, qy, qz, qw = _rotation_to_quaternion(T_stream_ref[:3, :3])
        return T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))

    def _header(self, seq: int, t_ns: int, frame_id: str = ""):
        return self._ts.types["std_msgs/msg/Header"](seq=seq, stamp=self._stamp(t_ns), frame_id=frame_id)

    # -- frames
    def _image(self, sensor: int, stream: str, frame_number: int, t_ns: int, pixels: np.ndarray,
               encoding: str, bytes_per_pixel: int, trailer: bool):
        T = self._ts.types
        h, w = pixels.shape[:2]
        t_bag = FIRST_FRAME_NS + int(t_ns)
        msg = T["sensor_msgs/msg/Image"](
            header=self._header(frame_number, t_bag, "1" if trailer else ""), height=h, width=w,
            encoding=encoding, is_bigendian=0, step=w * bytes_per_pixel,
            data=np.ascontiguousarray(pixels).view(np.uint8).ravel())
        extra = struct.pack("<f", self.depth_scale) if trailer else b""
        base = f"/device_0/sensor_{sensor}/{stream}"
        self._write(f"{base}/image/data", "sensor_msgs/msg/Image", msg, t_bag, extra)
        stamp_us = (DEVICE_CLOCK_START_NS + t_bag) // 1000
        system_ms = (EPOCH_S * 10**9 + t_bag) / 1e6
        for k, v in [("system_time", f"{system_ms:.6f}"), ("timestamp_domain", "Hardware Clock"),
                     ("Frame Counter", str(frame_number)), ("Frame Timestamp", str(stamp_us))]:
            self._kv(f"{base}/image/metadata", k, v, t_bag)

    def write_depth(self, frame_number: int, t_ns: int, depth_raw: np.ndarray) -> None:
        """One depth frame: (H,W) uint16 raw units (``depth_scale`` m each), time since start in ns."""
        if depth_raw.dtype != np.uint16 or depth_raw.shape != (self.depth.height, self.depth.width):
            raise ValueError(f"depth frame must be uint16 {self.depth.height}x{self.depth.width}")
        self._image(0, "Depth_0", frame_number, t_ns, depth_raw.astype("<u2"), "mono16", 2, self.sdk_trailer)

    def write_color(self, frame_number: int, t_ns: int, rgb: np.ndarray) -> None:
        """One color frame: (H,W,3) uint8 RGB, time since start in ns."""
        if rgb.dtype != np.uint8 or rgb.shape != (self.color.height, self.color.width, 3):
            raise ValueError(f"color frame must be uint8 {self.color.height}x{self.color.width}x3")
        self._image(1, "Color_0", frame_number, t_ns, rgb, "rgb8", 3, False)

    # -- lifecycle
    def __enter__(self) -> "RealSenseBagWriter":
        from rosbags.rosbag1 import Writer

        self._atomic = atomic_path(self.path)
        tmp = self._atomic.__enter__()
        tmp.unlink()  # rosbags refuses to overwrite
        self._writer = Writer(tmp)
        self._writer.open()
        self._write_static()
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            self._writer.close()
        finally:
            self._atomic.__exit__(exc_type, exc, tb)
        return False


def convert_bag_to_db3(bag_path: str | Path, db3_path: str | Path) -> Path:
    """Convert a librealsense bag to a ROS2 ``.db3`` with librealsense's own converter (atomic)."""
    import pyrealsense2 as rs

    db3_path = Path(db3_path)
    with tempfile.TemporaryDirectory(dir=db3_path.parent) as tmpdir:
        out = Path(tmpdir) / "converted.db3"
        rs.context().convert_bag_to_db3(str(bag_path), str(out))
        produced = out if out.is_file() else next(Path(tmpdir).rglob("*.db3"))
        with atomic_path(db3_path) as tmp:
            shutil.move(str(produced), tmp)
    return db3_path
