"""Per-frame work on a pool of threads, results in frame order.

The per-pixel steps (marker poses, inpainting, its check) spend a 1920x1080 frame's time in OpenCV:
PNG decode and encode, ArUco detection, ``cv2.inpaint``. OpenCV releases the GIL there, so threads
run frames side by side on the cores a step has; the numpy between them is short. Each result is
the one the serial loop gives: the work of a frame depends only on that frame.
"""

from __future__ import annotations

import os
import threading
from typing import Callable, Iterable, TypeVar

T = TypeVar("T")
R = TypeVar("R")

# frames decoded together by the chunked steps: enough for every thread, few enough to hold in
# memory at once (16 x 6 MB at 1920x1080)
CHUNK_FRAMES = 16


def chunks(items, size: int = CHUNK_FRAMES):
    """``items`` (a sequence) in consecutive slices of ``size``, the last one shorter."""
    return (items[start:start + size] for start in range(0, len(items), size))


def frame_workers() -> int:
    """Threads for per-frame work: the step's thread budget (``$OMP_NUM_THREADS``, which
    ``defs/step_threads`` sets in each step process of the multiprocess executor, or the user does),
    else every core of the machine."""
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    if value.isdigit() and int(value) > 0:
        return int(value)
    return os.cpu_count() or 1


def per_thread(factory: Callable[[], T]) -> Callable[[], T]:
    """A getter of one ``factory()`` object per thread, built on the thread's first call: for
    the objects a frame's work keeps (an ArUco detector), which OpenCV does not promise are
    thread-safe."""
    local = threading.local()

    def get() -> T:
        if not hasattr(local, "obj"):
            local.obj = factory()
        return local.obj

    return get


def map_frames(fn: Callable[[T], R], items: Iterable[T], *, workers: int | None = None,
               progress: Callable[[int], None] | None = None) -> list[R]:
    """``[fn(item) for item in items]`` on ``workers`` threads (default :func:`frame_workers`),
    in order; ``progress(1)`` after each item in order. The first error is raised once the items
    already running have ended; one worker runs the plain loop."""
    from concurrent.futures import ThreadPoolExecutor

    items = list(items)
    workers = max(1, workers or frame_workers())
    out: list[R] = []
    if workers == 1 or len(items) < 2:
        for item in items:
            out.append(fn(item))
            if progress:
                progress(1)
        return out
    with ThreadPoolExecutor(workers, thread_name_prefix="frames") as pool:
        futures = [pool.submit(fn, item) for item in items]
        try:
            for f in futures:
                out.append(f.result())
                if progress:
                    progress(1)
        except BaseException:
            for f in futures:
                f.cancel()
            raise
    return out
