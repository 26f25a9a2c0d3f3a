"""What the local multiprocess executor's forkserver prepares for its step processes: the thread
budget, the step registry it follows, and a garbage collector that leaves the preloaded modules alone.

The multiprocess executor runs up to ``max_concurrent`` steps at once (Dagster's default: one per
core). Each step's libraries (torch's intra-op pool, OpenMP in Open3D, OpenBLAS, OpenCV) size their
thread pools to the whole machine, so two concurrent steps on 2 cores run 4+ busy threads; torch's
OpenMP barriers then wait on descheduled threads (``kneenav bench throughput`` measured label
propagation at 104 s beside the registration under multiprocess, 58 s alone in-process).

This module is the first of ``deployment.PRELOAD_MODULES``: the executor's forkserver imports it
before torch, Open3D and OpenCV, and every step process it forks inherits the budget. Importing it
anywhere else (a test, the in-process executor) changes nothing: it acts only inside a forkserver.

The budget then follows the steps that run: the forkserver keeps a step registry
(``lib/frame_pool.py``: a folder named by ``$KNEENAV_STEP_REGISTRY``, one entry per step process,
entered as the process forks), and a step's frame pools and torch size themselves to the cores //
the live entries at each chunk of frames and each training epoch. Most of a session's path is a
chain, one step at a time, which then runs on every core, where a budget fixed at the fork held
it to cores // max_concurrent (one core of two).

``$KNEENAV_STEP_THREADS`` overrides the budget with a fixed one (no registry); ``0`` leaves the
libraries' own defaults.

Each step process also starts with ``gc.freeze()``: the objects of the preloaded modules (Dagster,
torch, Open3D, pandas: millions) are never garbage, and without it the step's first full
collection walks all of them, about 0.4 s of each step's start measured under cProfile, and
writes to every page holding one (copy-on-write memory the step then owns).
"""

from __future__ import annotations

import os
import sys

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def step_threads(cpu_count: int | None = None, max_concurrent: int | None = None) -> int:
    """Threads per step: ``$KNEENAV_STEP_THREADS`` when set, else cores // concurrent steps (>= 1).

    ``max_concurrent`` defaults as Dagster's multiprocess executor does
    (``$DAGSTER_MULTIPROCESS_EXECUTOR_MAX_CONCURRENT``, else one step per core)."""
    if os.environ.get("KNEENAV_STEP_THREADS", "").strip():
        from ..lib.errors import KneeNavError

        value = os.environ["KNEENAV_STEP_THREADS"].strip()
        if not value.isdigit():
            raise KneeNavError(f"KNEENAV_STEP_THREADS={value!r}: expected a whole number of threads (0: no budget)")
        return int(value)
    cores = cpu_count or os.cpu_count() or 1
    concurrent = max_concurrent or int(os.environ.get("DAGSTER_MULTIPROCESS_EXECUTOR_MAX_CONCURRENT") or cores)
    return max(1, cores // max(1, concurrent))


def in_forkserver() -> bool:
    """True in the process that multiprocessing's forkserver runs (started as ``python -c 'from
    multiprocessing.forkserver import main; ...'``)."""
    return any("multiprocessing.forkserver" in arg for arg in getattr(sys, "orig_argv", ()))


def apply_budget(threads: int) -> None:
    """Cap the thread pools of this process (and of processes forked from it) at ``threads``.
    The environment reaches the libraries that read it at load; torch and OpenCV are told directly."""
    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)
    import cv2
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


def start_step_registry() -> str:
    """In the forkserver: a step registry folder (removed when the forkserver exits), named in
    ``$KNEENAV_STEP_REGISTRY`` for the children (:func:`prepare_forkserver` enters each step in
    it as it forks)."""
    import atexit
    import shutil
    import tempfile

    from ..lib.frame_pool import REGISTRY_VARIABLE

    registry = tempfile.mkdtemp(prefix="kneenav-steps-")
    os.environ[REGISTRY_VARIABLE] = registry
    atexit.register(shutil.rmtree, registry, True)
    return registry


def prepare_forkserver() -> None:
    """Run once in the forkserver, before the other preloaded modules: the budget (fixed, or a
    registry that each step process joins as it forks), and ``gc.freeze()`` in each step process.
    Only the forkserver's direct children are steps: a subprocess that a step starts is part of it."""
    threads = step_threads()
    registry = None
    if threads > 0:
        apply_budget(threads)
        if not os.environ.get("KNEENAV_STEP_THREADS", "").strip():
            registry = start_step_registry()
    server = os.getpid()

    def in_step_process() -> None:
        if os.getppid() != server:
            return
        import gc

        gc.freeze()
        if registry:
            from ..lib.frame_pool import register_step

            register_step(registry)

    os.register_at_fork(after_in_child=in_step_process)


if in_forkserver():
    prepare_forkserver()
