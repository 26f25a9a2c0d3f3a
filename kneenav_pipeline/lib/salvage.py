"""Readers for truncated recordings: every message before the damage, none after it.

A RealSense recording cut short (the recorder crashed, the disk filled, a copy stopped) has no
ROS1 index (it is written last) and, for ``.db3``, a SQLite header that promises pages the file no
longer has; rosbags refuses both. These readers scan what is there instead and offer the small
part of rosbags' ``AnyReader`` interface that :mod:`.recording` uses (``connections`` with
``topic``/``msgtype``/``msgcount``, ``messages(connections=...)``, ``deserialize``,
``start_time``/``end_time`` and ``time_span(connections)`` in ns, ``close``).

A recorder killed mid-write leaves the last chunk's header as it starts one: data length 0 (the
length is written when the chunk closes), the compressed bytes after it, and no index. Such a
chunk is decompressed as a stream up to where its bytes end, and its complete records are kept,
as those of a cut uncompressed chunk are.

ROS1 bag format: http://wiki.ros.org/Bags/Format/2.0 (records of header fields ``name=value`` and
data; ops 0x02 message, 0x03 bag header, 0x05 chunk, 0x07 connection).
"""

from __future__ import annotations

import bz2
import os
import shutil
import sqlite3
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

_OP_MSG, _OP_BAG_HEADER, _OP_CHUNK, _OP_CONNECTION = 0x02, 0x03, 0x05, 0x07
_BAG_MAGIC = b"#ROSBAG V2.0\n"


@dataclass
class SalvagedConnection:
    id: int
    topic: str
    msgtype: str          # ROS2-style name, e.g. "sensor_msgs/msg/Image"
    msgcount: int = 0


def _ros2_name(ros1_type: str) -> str:
    pkg, _, name = ros1_type.partition("/")
    return f"{pkg}/msg/{name}" if "/msg/" not in ros1_type else ros1_type


def record_fields(header: bytes) -> dict[str, bytes]:
    """The ``name=value`` fields of a ROS1 bag record header (values as raw bytes)."""
    out, pos = {}, 0
    while pos + 4 <= len(header):
        (n,) = struct.unpack_from("<I", header, pos)
        field = header[pos + 4: pos + 4 + n]
        if len(field) < n:
            break
        name, _, value = field.partition(b"=")
        out[name.decode("ascii", "replace")] = value
        pos += 4 + n
    return out


def _records(buf: memoryview, base: int = 0) -> Iterator[tuple[dict, int, int]]:
    """Complete records in ``buf``: (header fields, data offset, data length); stops at a partial one."""
    pos = 0
    while pos + 4 <= len(buf):
        (hlen,) = struct.unpack_from("<I", buf, pos)
        if pos + 4 + hlen + 4 > len(buf):
            return
        header = bytes(buf[pos + 4: pos + 4 + hlen])
        (dlen,) = struct.unpack_from("<I", buf, pos + 4 + hlen)
        data_at = pos + 8 + hlen
        if data_at + dlen > len(buf):
            return
        yield record_fields(header), base + data_at, dlen
        pos = data_at + dlen


class SalvagedBag:
    """A ROS1 bag read record by record up to the first incomplete record."""

    def __init__(self, path: Path, typestore) -> None:
        self.path, self._typestore = Path(path), typestore
        self._f: BinaryIO = open(self.path, "rb")
        self.connections: list[SalvagedConnection] = []
        by_id: dict[int, SalvagedConnection] = {}
        # (connection id, time ns, chunk position or -1, offset, length)
        self._index: list[tuple[int, int, int, int, int]] = []
        self._chunk_cache: tuple[int, bytes] | None = None
        # chunk data position -> (compression, compressed length, complete: False for a cut chunk)
        self._compression: dict[int, tuple[str, int, bool]] = {}
        try:
            self._scan(by_id)
        except BaseException:
            self._f.close()          # a file too damaged to scan must not leave its handle open
            raise
        times = [t for _, t, *_ in self._index]
        self.start_time = min(times) if times else 0
        self.end_time = max(times) if times else 0

    def _scan(self, by_id: dict[int, SalvagedConnection]) -> None:
        size = os.fstat(self._f.fileno()).st_size
        pos = len(_BAG_MAGIC)
        self._f.seek(0)
        if self._f.read(pos) != _BAG_MAGIC:
            raise ValueError("not a ROS1 bag")
        while pos + 8 <= size:
            self._f.seek(pos)
            (hlen,) = struct.unpack("<I", self._f.read(4))
            header = self._f.read(hlen)
            raw_dlen = self._f.read(4)
            if len(header) < hlen or len(raw_dlen) < 4:
                return
            (dlen,) = struct.unpack("<I", raw_dlen)
            data_at = pos + 8 + hlen
            fields = record_fields(header)
            op = fields.get("op", b"\0")[0]
            if op == _OP_CHUNK:
                compression = fields.get("compression", b"none").decode()
                if compression == "none":
                    # a cut chunk still holds whole records up to the cut
                    self._f.seek(data_at)
                    inner = memoryview(self._f.read(min(dlen, size - data_at)))
                    self._scan_inner(inner, data_at, -1, by_id)
                elif dlen > 0 and data_at + dlen <= size and self._whole_chunk(compression, data_at, dlen):
                    self._scan_inner(memoryview(self._chunk_cache[1]), 0, data_at, by_id)
                else:
                    # the chunk being written when the recording stopped: its length is 0 or runs
                    # past the end; what decompresses before the end holds whole records
                    cut = size - data_at if dlen == 0 else min(dlen, size - data_at)
                    self._f.seek(data_at)
                    inner = memoryview(self._decompress_prefix(compression, self._f.read(cut)))
                    self._compression[data_at] = (compression, cut, False)
                    self._scan_inner(inner, 0, data_at, by_id)
                    return                   # nothing after a cut chunk can be trusted
            elif op == _OP_CONNECTION:
                self._add_connection(fields, data_at, dlen, by_id, None)
            elif op == _OP_MSG:
                self._add_message(fields, -1, data_at, dlen, by_id)
            if data_at + dlen > size:
                return
            pos = data_at + dlen

    def _scan_inner(self, inner: memoryview, base: int, chunk_pos: int, by_id) -> None:
        for fields, at, dlen in _records(inner, base):
            op = fields.get("op", b"\0")[0]
            if op == _OP_CONNECTION:
                local = at - base
                self._add_connection(fields, at, dlen, by_id, bytes(inner[local: local + dlen]))
            elif op == _OP_MSG:
                self._add_message(fields, chunk_pos, at, dlen, by_id)

    @staticmethod
    def _decompress(compression: str, data: bytes) -> bytes:
        if compression == "bz2":
            return bz2.decompress(data)
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.decompress(data)
        raise ValueError(f"unknown chunk compression {compression!r}")

    def _whole_chunk(self, compression: str, data_at: int, dlen: int) -> bool:
        """Decompress a complete chunk into the cache; False when its bytes do not decompress."""
        self._f.seek(data_at)
        try:
            self._chunk_cache = (data_at, self._decompress(compression, self._f.read(dlen)))
        except ValueError:
            raise
        except Exception:
            return False
        self._compression[data_at] = (compression, dlen, True)
        return True

    @staticmethod
    def _decompress_prefix(compression: str, data: bytes) -> bytes:
        """What a cut compressed stream decodes to before its bytes end or turn to garbage."""
        if compression == "bz2":
            decomp = bz2.BZ2Decompressor()
        elif compression == "lz4":
            import lz4.frame

            decomp = lz4.frame.LZ4FrameDecompressor()
        else:
            raise ValueError(f"unknown chunk compression {compression!r}")
        out, step = [], 1 << 16
        for at in range(0, len(data), step):      # block by block: keep what precedes a bad block
            try:
                out.append(decomp.decompress(data[at: at + step]))
            except Exception:
                break
        return b"".join(out)

    def time_span(self, connections) -> tuple[int, int] | None:
        """First and last time (ns) of the readable messages on ``connections``."""
        wanted = {c.id for c in connections}
        times = [t for cid, t, *_ in self._index if cid in wanted]
        return (min(times), max(times)) if times else None

    def _add_connection(self, fields, data_at, dlen, by_id, data: bytes | None) -> None:
        cid = struct.unpack("<I", fields["conn"])[0]
        if cid in by_id:
            return
        if data is None:
            self._f.seek(data_at)
            data = self._f.read(dlen)
        conn_header = record_fields(data)
        topic = fields.get("topic", conn_header.get("topic", b"")).decode()
        conn = SalvagedConnection(cid, topic, _ros2_name(conn_header.get("type", b"").decode()))
        by_id[cid] = conn
        self.connections.append(conn)

    def _add_message(self, fields, chunk_pos, data_at, dlen, by_id) -> None:
        cid = struct.unpack("<I", fields["conn"])[0]
        sec, nsec = struct.unpack("<II", fields["time"])
        if cid in by_id:
            by_id[cid].msgcount += 1
            self._index.append((cid, sec * 10**9 + nsec, chunk_pos, data_at, dlen))

    def messages(self, connections=()) -> Iterator[tuple[SalvagedConnection, int, bytes]]:
        wanted = {c.id: c for c in connections} if connections else {c.id: c for c in self.connections}
        for cid, t, chunk_pos, at, dlen in self._index:
            if cid not in wanted:
                continue
            if chunk_pos < 0:
                self._f.seek(at)
                raw = self._f.read(dlen)
            else:
                if self._chunk_cache is None or self._chunk_cache[0] != chunk_pos:
                    compression, clen, complete = self._compression[chunk_pos]
                    self._f.seek(chunk_pos)
                    unpack = self._decompress if complete else self._decompress_prefix
                    self._chunk_cache = (chunk_pos, unpack(compression, self._f.read(clen)))
                raw = self._chunk_cache[1][at: at + dlen]
            yield wanted[cid], t, raw

    def deserialize(self, raw: bytes, msgtype: str):
        return self._typestore.deserialize_ros1(raw, msgtype)

    def close(self) -> None:
        self._f.close()


class SalvagedDb3:
    """A rosbag2 SQLite file whose tail is missing: rows are read in id order up to the damage.

    A copy with the SQLite header's page count set to the pages present is opened read-only, so
    SQLite reads what is there and reports "malformed" only where a page is missing.
    """

    def __init__(self, path: Path, typestore) -> None:
        self.path, self._typestore = Path(path), typestore
        self._tmpdir = tempfile.mkdtemp(prefix="kneenav-salvage-")
        self._db = None
        try:
            self._open(Path(self._tmpdir) / "recording.db3")
        except BaseException:
            self.close()            # a file too damaged to open must not leave its copy behind
            raise

    def _open(self, copy: Path) -> None:
        path = self.path
        with open(path, "rb") as src:
            header = bytearray(src.read(100))
            (page_size,) = struct.unpack(">H", header[16:18])
            page_size = 65536 if page_size == 1 else page_size
            pages = os.fstat(src.fileno()).st_size // page_size
            header[28:32] = struct.pack(">I", pages)
            src.seek(0)
            with open(copy, "wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
                dst.truncate(pages * page_size)
                dst.seek(0)
                dst.write(header)
        self._db = sqlite3.connect(f"file:{copy}?mode=ro", uri=True)
        topics = self._db.execute("SELECT id, name, type FROM topics").fetchall()
        by_id = {tid: SalvagedConnection(tid, name, typ) for tid, name, typ in topics}
        self._readable: list[tuple[int, int, int]] = []   # (row id, topic id, timestamp ns)
        try:
            # data is read too (and dropped): a row whose blob runs onto a missing page is damage
            for rid, tid, t, _ in self._db.execute("SELECT id, topic_id, timestamp, data FROM messages ORDER BY id"):
                if tid in by_id:
                    self._readable.append((rid, tid, t))
                    by_id[tid].msgcount += 1
        except sqlite3.DatabaseError:
            pass  # the damage: everything before it is kept
        self.connections = list(by_id.values())
        times = [t for *_, t in self._readable]
        self.start_time = min(times) if times else 0
        self.end_time = max(times) if times else 0

    def time_span(self, connections) -> tuple[int, int] | None:
        """First and last time (ns) of the readable messages on ``connections``."""
        wanted = {c.id for c in connections}
        times = [t for _, tid, t in self._readable if tid in wanted]
        return (min(times), max(times)) if times else None

    def messages(self, connections=()) -> Iterator[tuple[SalvagedConnection, int, bytes]]:
        wanted = {c.id: c for c in (connections or self.connections)}
        # one rowid lookup per readable row: a range scan may step onto a missing page first
        for rid, tid, t in self._readable:
            if tid in wanted:
                (data,) = self._db.execute("SELECT data FROM messages WHERE id = ?", (rid,)).fetchone()
                yield wanted[tid], t, data

    def deserialize(self, raw: bytes, msgtype: str):
        return self._typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
        shutil.rmtree(self._tmpdir, ignore_errors=True)
