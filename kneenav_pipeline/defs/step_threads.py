"""The thread budget of a step process under the local multiprocess executor.

The multiprocess executor runs up to ``max_concurrent`` steps at once (Dagster's default: one per
core). Each step's libraries (torch's intra-op pool, OpenMP in Open3D, OpenBLAS, OpenCV) size their
thread pools to the whole machine, so two concurrent steps on 2 cores run 4+ busy threads; torch's
OpenMP barriers then wait on descheduled threads (``kneenav bench throughput`` measured label
propagation at 104 s beside the registration under multiprocess, 58 s alone in-process).

This module is the first of ``deployment.PRELOAD_MODULES``: the executor's forkserver imports it
before torch, Open3D and OpenCV, and every step process it forks inherits the budget. Importing it
anywhere else (a test, the in-process executor) changes nothing: it acts only inside a forkserver.
``$KNEENAV_STEP_THREADS`` overrides the budget; ``0`` leaves the libraries' own defaults.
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


if in_forkserver() and step_threads() > 0:
    apply_budget(step_threads())
