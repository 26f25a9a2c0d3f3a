"""Recording -> frames at a fixed rate (FFmpeg's fps filter) with the depth frame nearest in time.

Color frames are decoded from the recording and piped as raw RGB into FFmpeg (ffmpeg-python with
imageio-ffmpeg's binary; FFmpeg cannot demux ROS bags); the frames its fps filter keeps come back
raw and are encoded by OpenCV (PNG or JPEG). The pipe runs at the source rate on the
recording's own clock: a dropped source frame repeats the previous one, so the fps filter picks
frames by recording time. Depth is matched per kept frame by timestamp (within half a depth frame
period, else marked missing) and saved as 16-bit PNG. Everything streams: memory stays bounded
whatever the recording length. Files appear atomically (written in a temporary folder, renamed).
"""

from __future__ import annotations

import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Iterator

import numpy as np

from .atomic import atomic_path
from .errors import KneeNavError
from .recording import Recording


def rate_slots(frames, src_fps: float) -> Iterator[tuple[int, object]]:
    """(slot, frame) on a constant-rate grid of the recording clock: slot = round((t - t0) *
    src_fps); a dropped frame's slot gets the previous frame again, a duplicate timestamp keeps
    the first. What the ingest pipes to FFmpeg, one slot per raw frame."""
    t0 = None
    last = None
    n = 0
    for f in frames:
        if t0 is None:
            t0 = f.t_ns
        slot = int(round((f.t_ns - t0) * src_fps / 1e9))
        while last is not None and n < slot:     # dropped frames: repeat the previous one
            yield n, last
            n += 1
        if n > slot:                              # duplicate timestamp: keep the first
            continue
        last = f
        yield n, f
        n += 1


def fixed_rate_frames(frames, src_fps: float, fps: float) -> Iterator[tuple[int, object]]:
    """(k, frame): the frames FFmpeg's fps filter keeps as outputs k = 0, 1, ... from the slots of
    :func:`rate_slots` (output k is slot :func:`kept_source_frame`), without running FFmpeg; ends
    at the last slot (FFmpeg may repeat the last frame once more at the very end)."""
    k = 0
    for n, f in rate_slots(frames, src_fps):
        while kept_source_frame(k, src_fps, fps) == n:
            yield k, f
            k += 1


def _slot_stream(frames, src_fps: float, slots: list):
    """Yield raw frames at a constant rate on the recording clock; ``slots[k]`` = (frame, t_ns)."""
    for _, f in rate_slots(frames, src_fps):
        slots.append((f.frame_number, f.t_ns))
        yield memoryview(np.ascontiguousarray(f.pixels)).cast("B")


def _widen_pipe(stream, nbytes: int) -> None:
    """Grow a Linux pipe to hold a whole frame: FFmpeg then wakes once per frame, not per 64 KiB."""
    try:
        import fcntl

        fcntl.fcntl(stream.fileno(), getattr(fcntl, "F_SETPIPE_SZ", 1031), min(max(nbytes, 1 << 16), 1 << 20))
    except (OSError, ImportError, ValueError):
        pass  # not Linux, or above /proc/sys/fs/pipe-max-size: the default pipe works, slower


def ffmpeg_executable(ffmpeg_exe: str | None = None) -> str:
    """``ffmpeg_exe`` when given, else imageio-ffmpeg's static FFmpeg build."""
    if ffmpeg_exe:
        return ffmpeg_exe
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


def kept_source_frame(k: int, src_fps: float, fps: float) -> int:
    """Index of the source frame FFmpeg's fps filter keeps as output ``k`` (for a recording
    without drops: its frame number). The filter (rounding "near") emits for output k the last
    input frame whose time is at most (k + 0.5) / fps (checked frame by frame in the tests)."""
    return int(np.floor((k + 0.5) * src_fps / fps + 1e-9))


def extract_frames(rec: Recording, out_dir: Path, *, fps: float = 10.0, image_format: str = "png",
                   jpeg_quality: int = 95, ffmpeg_exe: str | None = None, progress=None):
    """Write ``out_dir/color/NNNNNN.<ext>`` and ``out_dir/depth/NNNNNN.png``; return the index table.

    Columns: frame_index, color_frame_number, color_t_ns, depth_frame_number, depth_t_ns,
    color_depth_offset_ms, depth_missing, color_path, depth_path (relative to ``out_dir``).
    Depth is matched in a worker thread (its own reader of the file), and the kept frames are
    encoded in another, while the recording is decoded.
    """
    import queue
    import threading

    import cv2
    import ffmpeg
    import pandas as pd

    from .recording import RecordingWarning, open_recording

    ffmpeg_exe = ffmpeg_executable(ffmpeg_exe)
    color = rec.stream("color")
    src_fps = color.fps or 30.0
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        (work / "color").mkdir()
        (work / "depth").mkdir()
        ext = "jpg" if image_format == "jpg" else "png"
        # FFmpeg keeps the frames (its fps filter) and hands them back raw; OpenCV encodes them. Its
        # PNG (zlib level 1, RLE) decodes about 2x faster than FFmpeg's (paeth prediction) and is
        # smaller: on a simulated 1920x1080 frame 35-46 against 80-89 ms a decode, 3.2 against 3.7 MB
        # (2026-12-25), and the later steps decode every frame
        encode = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if ext == "jpg" else []
        proc = (ffmpeg.input("pipe:", format="rawvideo", pix_fmt="rgb24", s=f"{color.width}x{color.height}",
                             r=src_fps)
                .filter("fps", fps=fps)
                .output("pipe:", format="rawvideo", pix_fmt="bgr24")
                .global_args("-loglevel", "error", "-nostdin")
                .run_async(pipe_stdin=True, pipe_stdout=True, pipe_stderr=True, cmd=ffmpeg_exe))
        frame_bytes = 3 * color.width * color.height
        _widen_pipe(proc.stdin, frame_bytes)
        _widen_pipe(proc.stdout, frame_bytes)
        # stderr is drained in a thread so a chatty FFmpeg can never block on a full pipe
        err_chunks: list[bytes] = []
        drain = threading.Thread(target=lambda: err_chunks.append(proc.stderr.read()), daemon=True)
        drain.start()
        failure: list[BaseException] = []

        def write_kept():
            """Encode each frame FFmpeg keeps as color/NNNNNN.<ext>, :func:`.frame_pool.frame_workers`
            at a time (cv2 releases the GIL)."""
            from concurrent.futures import ThreadPoolExecutor

            from .frame_pool import frame_workers

            workers = frame_workers()

            def encode_one(k, buf):
                bgr = np.frombuffer(buf, np.uint8).reshape(color.height, color.width, 3)
                if not cv2.imwrite(str(work / "color" / f"{k:06d}.{ext}"), bgr, encode):
                    raise OSError(f"cannot write {work / 'color'} frame {k}")

            k, pending = 0, []
            try:
                with ThreadPoolExecutor(workers) as pool:
                    while len(buf := proc.stdout.read(frame_bytes)) == frame_bytes:
                        pending.append(pool.submit(encode_one, k, buf))
                        k += 1
                        if len(pending) > workers:       # a frame in flight per encoder, no more
                            pending.pop(0).result()
                    for f in pending:
                        f.result()
            except BaseException as e:  # reported in the caller's thread
                failure.append(e)
                while proc.stdout.read(1 << 20):     # keep FFmpeg's pipe flowing so it can finish
                    pass

        writer = threading.Thread(target=write_kept, daemon=True)
        writer.start()
        todo: queue.Queue = queue.Queue()
        depth_rows: dict[int, dict] = {}

        def depth_worker():
            try:
                with warnings.catch_warnings():      # the caller has been told (truncation, assumed units)
                    warnings.simplefilter("ignore", RecordingWarning)
                    depth_rec = open_recording(rec.path)
                with depth_rec:
                    _match_depth(depth_rec, iter(todo.get, None), work, depth_rows)
            except BaseException as e:  # reported in the caller's thread
                failure.append(e)

        worker = threading.Thread(target=depth_worker, daemon=True)
        worker.start()
        slots: list = []
        queued = 0
        try:
            for raw in _slot_stream(rec.iter_color(), src_fps, slots):
                proc.stdin.write(raw)
                while kept_source_frame(queued, src_fps, fps) < len(slots):
                    todo.put((queued, slots[kept_source_frame(queued, src_fps, fps)][1]))
                    queued += 1
                if progress:
                    progress(1)
        except BrokenPipeError:
            pass
        finally:
            proc.stdin.close()
            writer.join()
            proc.wait()
            drain.join()
        written = sorted((work / "color").glob(f"*.{ext}"))
        for k in range(queued, len(written)):      # outputs past the last slot: the last frame
            todo.put((k, slots[min(kept_source_frame(k, src_fps, fps), len(slots) - 1)][1]))
        todo.put(None)
        worker.join()
        if proc.returncode != 0:
            err = b"".join(err_chunks).decode(errors="replace")
            raise KneeNavError(f"ffmpeg failed on {rec.path}: {(err.strip().splitlines() or ['?'])[-1]}")
        if failure:
            raise failure[0]
        rows = []
        for k, path in enumerate(written):
            number, t_ns = slots[min(kept_source_frame(k, src_fps, fps), len(slots) - 1)]
            rows.append({"frame_index": k, "color_frame_number": number, "color_t_ns": t_ns,
                         "color_path": f"color/{path.name}", **depth_rows[k]})
        for sub in ("color", "depth"):
            dest = out_dir / sub
            dest.mkdir(parents=True, exist_ok=True)
            for f in (work / sub).iterdir():
                if sub == "depth" and int(f.stem) >= len(written):
                    continue                              # predicted beyond what FFmpeg wrote
                f.replace(dest / f.name)
        # remove frames of an earlier, longer run of this session: never mix old and new frames
        keep = {r["color_path"] for r in rows} | {r["depth_path"] for r in rows if r["depth_path"]}
        for sub in ("color", "depth"):
            for f in (out_dir / sub).iterdir():
                if f"{sub}/{f.name}" not in keep:
                    f.unlink()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    cols = ["frame_index", "color_frame_number", "color_t_ns", "depth_frame_number", "depth_t_ns",
            "color_depth_offset_ms", "depth_missing", "color_path", "depth_path"]
    return pd.DataFrame(rows, columns=cols)


def _match_depth(rec: Recording, wanted, work: Path, out: dict[int, dict]) -> None:
    """Nearest depth frame in time for each (frame_index, color t_ns) of ``wanted`` (increasing
    times), by a two-pointer walk over the depth stream; fills ``out[frame_index]``."""
    import cv2

    depth_fps = rec.stream("depth").fps or 30.0
    tol_ns = 0.5e9 / depth_fps
    it = rec.iter_depth()
    prev, cur = None, next(it, None)
    for k, t in wanted:
        while cur is not None and cur.t_ns < t:
            prev, cur = cur, next(it, None)
        cands = [f for f in (prev, cur) if f is not None]
        best = min(cands, key=lambda f: abs(f.t_ns - t)) if cands else None
        if best is None or abs(best.t_ns - t) > tol_ns:
            out[k] = dict(depth_frame_number=-1, depth_t_ns=-1, color_depth_offset_ms=np.nan,
                          depth_missing=True, depth_path="")
            continue
        name = f"depth/{k:06d}.png"
        with atomic_path(work / name) as tmp:
            if not cv2.imwrite(str(tmp), best.pixels):
                raise OSError(f"cannot write {work / name}")
        out[k] = dict(depth_frame_number=best.frame_number, depth_t_ns=best.t_ns,
                      color_depth_offset_ms=(best.t_ns - t) / 1e6, depth_missing=False, depth_path=name)
