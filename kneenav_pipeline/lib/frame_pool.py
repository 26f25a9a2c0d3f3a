"""Per-frame work on a pool of threads, results in frame order.

The per-pixel steps (marker poses, inpainting, its check) spend a 1920x1080 frame's time in OpenCV:
PNG decode and encode, ArUco detection, ``cv2.inpaint``. OpenCV releases the GIL there, so threads
run frames side by side on the cores a step has; the numpy between them is short. Each result is
the one the serial loop gives: the work of a frame depends only on that frame.

The cores a step has (:func:`frame_workers`) follow the steps that run beside it when the step
runs under a step registry (``$KNEENAV_STEP_REGISTRY``, a folder with one file per running step
process named by its pid; ``defs/step_threads`` keeps one for the local multiprocess executor):
the machine's cores shared by the live entries. A step alone in a run's chain then uses every
core, two concurrent steps half each, and the split moves as steps start and end.
:func:`sync_library_threads` hands the budget to torch and OpenCV, whose pools are set per call
site (the calling thread's, for torch's OpenMP); :func:`map_frames` and each training epoch call it.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterable, TypeVar

T = TypeVar("T")
R = TypeVar("R")

# frames decoded together by the chunked steps: enough for every thread, few enough to hold in
# memory at once (16 x 6 MB at 1920x1080)
CHUNK_FRAMES = 16


def chunks(items, size: int = CHUNK_FRAMES):
    """``items`` (a sequence) in consecutive slices of ``size``, the last one shorter."""
    return (items[start:start + size] for start in range(0, len(items), size))


REGISTRY_VARIABLE = "KNEENAV_STEP_REGISTRY"


def register_step(registry: str | os.PathLike, pid: int | None = None) -> Path:
    """Enter process ``pid`` (default this one) in the step ``registry`` folder; returns its entry.
    Entries are never removed by their process (a step process may end by ``os._exit``):
    :func:`running_steps` drops those whose process has ended."""
    entry = Path(registry) / str(pid or os.getpid())
    entry.touch()
    return entry


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:            # another user's process holds the pid: alive
        return True
    return True


def running_steps(registry: str | os.PathLike) -> int:
    """The live step processes entered in ``registry`` (at least 1: the caller is one); entries
    of ended processes are removed on the way."""
    live = 0
    try:
        names = os.listdir(registry)
    except FileNotFoundError:
        return 1
    for name in names:
        if not name.isdigit():
            continue
        if _alive(int(name)):
            live += 1
        else:
            Path(registry, name).unlink(missing_ok=True)
    return max(1, live)


# a step sees its share grow only once fewer steps have run for this long: Dagster starts the next
# step of a chain about a second after the last one ends, and a share taken in that gap would
# oversubscribe the cores when the next one starts (a training holds its threads for an epoch)
RAISE_AFTER_S = 2.0


class StepCount:
    """The number of running steps this process shares the cores with: a rise is taken at once,
    a fall only after it has lasted :data:`RAISE_AFTER_S` seconds."""

    def __init__(self, raise_after_s: float = RAISE_AFTER_S):
        self.raise_after_s = raise_after_s
        self.steps: int | None = None
        self.fewer_since: float | None = None
        self.lock = threading.Lock()

    def update(self, live: int, now: float) -> int:
        """The count to share by, given ``live`` steps running at ``now`` (s, monotonic)."""
        with self.lock:
            if self.steps is None or live >= self.steps:
                self.steps, self.fewer_since = live, None
                return self.steps
            if self.fewer_since is None:
                self.fewer_since = now
            if now - self.fewer_since >= self.raise_after_s:
                self.steps, self.fewer_since = live, None
            return self.steps


STEP_COUNT = StepCount()


def step_registry() -> str:
    """The step registry folder this process runs under (``$KNEENAV_STEP_REGISTRY``), "" for none."""
    return os.environ.get(REGISTRY_VARIABLE, "").strip()


def frame_workers(cpu_count: int | None = None) -> int:
    """Threads this step may use now: under a step registry (``$KNEENAV_STEP_REGISTRY``) the
    ``cpu_count`` cores (default the machine's) // the running steps (:class:`StepCount`: a
    fall in their number counts once it has lasted :data:`RAISE_AFTER_S`), at least 1; else the
    step's fixed budget (``$OMP_NUM_THREADS``, which ``defs/step_threads`` sets in each step
    process of the multiprocess executor, or the user does); else every core."""
    cores = cpu_count or os.cpu_count() or 1
    registry = step_registry()
    if registry:
        return max(1, cores // STEP_COUNT.update(running_steps(registry), time.monotonic()))
    value = os.environ.get("OMP_NUM_THREADS", "").strip()
    if value.isdigit() and int(value) > 0:
        return int(value)
    return cores


def sync_library_threads() -> int:
    """Under a step registry, size torch's intra-op pool (for the calling thread: torch's OpenMP
    count is per thread) and OpenCV's to :func:`frame_workers` now; returns that budget. Without
    a registry nothing is changed (the in-process executor, tests, a user's own settings). Torch
    is not imported here: a step that has not loaded it has no pool to size."""
    threads = frame_workers()
    if not step_registry():
        return threads
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    cv2 = sys.modules.get("cv2")
    if cv2 is not None and cv2.getNumThreads() != threads:
        cv2.setNumThreads(threads)
    return threads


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
    budget = sync_library_threads()
    workers = max(1, workers or budget)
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
