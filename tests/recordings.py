"""Recording files for tests: tiny simulated bags, message-by-message rewrites, the real D435 file."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from kneenav_pipeline.lib.camera import Intrinsics, make_T
from kneenav_pipeline.lib.rs_codec import typestores
from kneenav_pipeline.sim.realsense_writer import RealSenseBagWriter
from tests.conftest import SHARED_DATA

REAL_D435_BAG = SHARED_DATA / "realsense" / "d435_single_depth_color_640x480.bag"


def real_d435_bag() -> Path:
    """librealsense's real D435 test recording (../shared/data/realsense); skips when absent."""
    if not REAL_D435_BAG.is_file():
        pytest.skip(f"real recording {REAL_D435_BAG} is absent")
    return REAL_D435_BAG


def tiny_bag(path, drop_depth=False, drop_color=False, drop_tf=False, encoding_color="rgb8", n=3):
    d, c = Intrinsics.from_hfov(16, 12, 87), Intrinsics.from_hfov(16, 12, 69)
    w = RealSenseBagWriter(path, depth=d, color=c, fps=30, T_color_depth=make_T(t=[-15, 0, 0]))
    with w:
        for i in range(n):
            if not drop_depth:
                w.write_depth(i, i * 33_333_333, np.full((12, 16), 500, np.uint16))
            if not drop_color:
                w.write_color(i, i * 33_333_333, np.zeros((12, 16, 3), np.uint8))
    return path


def rewrite_bag(src, dst, drop=(), edit=None, add_imu=False, retime=None, lz4_chunk_bytes=None):
    """Copy a bag message by message in time order, dropping topics that contain a string in
    ``drop``, editing messages with ``edit(topic, msg)``, moving bag times with
    ``retime(topic, t_ns) -> t_ns``, optionally adding a D435i gyro stream. Uncompressed, or LZ4
    chunks closed past ``lz4_chunk_bytes`` of messages."""
    from rosbags.rosbag1 import Reader, Writer

    ts = typestores()[0]
    conns = {}
    w = Writer(dst)
    if lz4_chunk_bytes:
        w.set_compression(Writer.CompressionFormat.LZ4)
        w.chunk_threshold = int(lz4_chunk_bytes)
    with Reader(src) as r, w:
        def conn(topic, msgtype):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            return conns[topic]

        for c, t, raw in r.messages():
            if any(d in c.topic for d in drop):
                continue
            if edit is not None:
                msg = ts.deserialize_ros1(raw, c.msgtype)
                msg = edit(c.topic, msg)
                raw = ts.serialize_ros1(msg, c.msgtype)
            w.write(conn(c.topic, c.msgtype), retime(c.topic, t) if retime else t, raw)
        if add_imu:
            T = ts.types
            base = "/device_0/sensor_2/Gyro_0"
            w.write(conn(f"{base}/info", "realsense_msgs/msg/StreamInfo"), 1,
                    ts.serialize_ros1(T["realsense_msgs/msg/StreamInfo"](fps=200, encoding="xyz32f",
                                                                         is_recommended=True),
                                      "realsense_msgs/msg/StreamInfo"))
            for i in range(20):
                v = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.01 * i, z=0.0)
                q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
                stamp = T["builtin_interfaces/msg/Time"](sec=1, nanosec=i * 5_000_000)
                imu = T["sensor_msgs/msg/Imu"](
                    header=T["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id=""), orientation=q,
                    orientation_covariance=np.zeros(9), angular_velocity=v,
                    angular_velocity_covariance=np.zeros(9), linear_acceleration=v,
                    linear_acceleration_covariance=np.zeros(9))
                w.write(conn(f"{base}/imu/data", "sensor_msgs/msg/Imu"), 1_000_000 + i * 5_000_000,
                        ts.serialize_ros1(imu, "sensor_msgs/msg/Imu"))
    return dst


def playback(path: Path, attempts: int = 4) -> dict:
    """Every frame librealsense plays from the file, read through its sensor API.

    Sensors stream into one frame queue that keeps every frame, with playback in non-real-time
    mode, so a busy CI machine cannot drop frames the way the real-time pipeline does. Playback
    can still begin when the first sensor starts, before ``pause`` takes hold, so a stream whose
    sensor starts later may lose its first frames (CI once got the real bag's depth frames and
    not its one color frame); a play that left a stream with no frame at all is played again,
    up to ``attempts`` times.
    """
    for _ in range(attempts):
        out = _play_once(path)
        if all(out[f"{key}_stamps"] for key in ("depth", "color") if f"{key}_intr" in out):
            break
    return out


def _play_once(path: Path) -> dict:
    import pyrealsense2 as rs

    dev = rs.context().load_device(str(path))
    dev.as_playback().set_real_time(False)
    queue = rs.frame_queue(100_000, keep_frames=True)
    out = {"depth_frames": set(), "color_frames": set(), "depth_images": {}, "color_images": {},
           "depth_stamps": {}, "color_stamps": {}}      # stamps: frame number -> timestamp (ms)
    started = []
    dev.as_playback().pause()
    for sensor in dev.query_sensors():
        profiles = [p for p in sensor.get_stream_profiles() if p.stream_type() in (rs.stream.depth, rs.stream.color)]
        for p in profiles:
            vp = p.as_video_stream_profile()
            key = "depth" if p.stream_type() == rs.stream.depth else "color"
            out[f"{key}_intr"], out[f"{key}_profile"] = vp.get_intrinsics(), vp
            if key == "depth":
                out["depth_scale"] = sensor.as_depth_sensor().get_depth_scale()
                out["fps"] = vp.fps()
        if profiles:
            sensor.open(profiles)
            sensor.start(queue)
            started.append(sensor)
    dev.as_playback().resume()       # paused until every sensor streams: no frame is lost at the start
    extr = out["depth_profile"].get_extrinsics_to(out["color_profile"])
    out["t_depth_to_color_m"] = np.array(extr.translation)
    out["R_depth_to_color"] = np.array(extr.rotation).reshape(3, 3).T     # rs2 rotation is column-major
    out["duration_s"] = dev.as_playback().get_duration().total_seconds()
    playback = dev.as_playback()
    start = time.monotonic()
    got_any = False
    while time.monotonic() - start < 300:
        ok, f = queue.try_wait_for_frame(500)
        if not ok:
            # a busy machine may start playback late: stop once playback has run and ended
            stopped = playback.current_status() == rs.playback_status.stopped
            if stopped and (got_any or time.monotonic() - start > 30):
                break
            continue
        got_any = True
        key = "depth" if f.get_profile().stream_type() == rs.stream.depth else "color"
        out[f"{key}_frames"].add(f.get_frame_number())
        out[f"{key}_stamps"][f.get_frame_number()] = f.get_timestamp()
        out[f"{key}_images"][f.get_frame_number()] = np.asanyarray(f.get_data()).copy()
    for sensor in started:
        sensor.stop()
        sensor.close()
    return out


def cut_off_compressed_copy(src: Path, dst: Path, keep_of_last_chunk: float) -> Path:
    """``src`` (a compressed bag of two or more chunks) as a recorder killed while writing its
    last chunk leaves it: the bag header's index position 0 (it is written on close), the last
    chunk's header with size and data length 0 (filled in when the chunk closes), then only
    ``keep_of_last_chunk`` of that chunk's compressed bytes, and no index after it."""
    import struct

    from kneenav_pipeline.lib.salvage import record_fields

    data = src.read_bytes()
    pos, chunks = 13, []
    while pos + 8 <= len(data):
        (hlen,) = struct.unpack_from("<I", data, pos)
        fields = record_fields(data[pos + 4: pos + 4 + hlen])
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        if fields.get("op") == b"\x05":
            chunks.append((pos, hlen, dlen))
        pos += 8 + hlen + dlen
    assert len(chunks) >= 2, "needs a bag of two or more chunks"
    at, hlen, dlen = chunks[-1]
    out = bytearray(data[: at + 8 + hlen])
    header = bytes(out[at + 4: at + 4 + hlen])
    i = header.index(b"size=") + 5
    out[at + 4 + i: at + 4 + i + 4] = b"\0\0\0\0"                      # chunk size unknown yet
    out[at + 4 + hlen: at + 8 + hlen] = b"\0\0\0\0"                    # data length unknown yet
    out += data[at + 8 + hlen: at + 8 + hlen + int(dlen * keep_of_last_chunk)]
    bag_header = bytes(out[17: 17 + struct.unpack_from("<I", out, 13)[0]])
    j = bag_header.index(b"index_pos=") + 10
    out[17 + j: 17 + j + 8] = b"\0" * 8                                   # no index written
    dst.write_bytes(bytes(out))
    return dst
