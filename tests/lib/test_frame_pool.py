"""lib/frame_pool.py: the threaded per-frame map keeps the serial loop's order and errors."""

import threading
import time

import pytest

from kneenav_pipeline.lib.frame_pool import frame_workers, map_frames


def test_map_frames_keeps_order_and_counts_progress_on_threads():
    names = set()

    def slow_square(k):
        names.add(threading.current_thread().name)
        time.sleep(0.02 * (5 - k % 5))        # later items finish first
        return k * k

    done = []
    assert map_frames(slow_square, range(10), workers=3, progress=done.append) == [k * k for k in range(10)]
    assert done == [1] * 10
    assert len(names) > 1 and all(n.startswith("frames") for n in names)
    assert map_frames(slow_square, range(4), workers=1) == [0, 1, 4, 9]
    assert map_frames(slow_square, [], workers=3) == []


def test_map_frames_raises_the_first_error_of_the_frames():
    def fails_on_3(k):
        if k == 3:
            raise ValueError(f"frame {k} is bad")
        return k

    with pytest.raises(ValueError, match="frame 3 is bad"):
        map_frames(fails_on_3, range(8), workers=2)


def test_frame_workers_follow_the_step_budget(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert frame_workers() == 1
    monkeypatch.setenv("OMP_NUM_THREADS", "")
    assert frame_workers() >= 1


def test_a_fall_in_the_running_steps_counts_once_it_has_lasted():
    from kneenav_pipeline.lib.frame_pool import StepCount

    count = StepCount(raise_after_s=2.0)
    assert count.update(2, now=0.0) == 2
    assert count.update(1, now=0.5) == 2           # the gap between two steps of a chain
    assert count.update(2, now=1.2) == 2           # the next step started: still two
    assert count.update(1, now=3.0) == 2           # alone again, from t = 3 s ...
    assert count.update(1, now=4.9) == 2
    assert count.update(1, now=5.0) == 1           # ... for 2 s: the share grows
    assert count.update(3, now=5.1) == 3           # a rise counts at once


def test_under_a_step_registry_the_cores_are_shared_by_the_live_steps(monkeypatch, tmp_path):
    """cores // live entries (at least 1); an ended process's entry is removed; the registry
    overrides $OMP_NUM_THREADS; torch's pool follows the budget only under a registry."""
    import subprocess
    import sys

    import torch

    from kneenav_pipeline.lib import frame_pool
    from kneenav_pipeline.lib.frame_pool import (REGISTRY_VARIABLE, StepCount, register_step, running_steps,
                                                 sync_library_threads)

    monkeypatch.setattr(frame_pool, "STEP_COUNT", StepCount(raise_after_s=0.0))   # every fall at once

    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    beside = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        register_step(tmp_path)                          # this process
        register_step(tmp_path, ended.pid)
        (tmp_path / "not-a-pid").touch()                 # left alone, not counted
        assert running_steps(tmp_path) == 1 and not (tmp_path / str(ended.pid)).exists()
        monkeypatch.setenv("OMP_NUM_THREADS", "3")
        monkeypatch.setenv(REGISTRY_VARIABLE, str(tmp_path))
        assert frame_workers(cpu_count=4) == 4 and frame_workers(cpu_count=1) == 1
        register_step(tmp_path, beside.pid)
        assert running_steps(tmp_path) == 2
        assert frame_workers(cpu_count=4) == 2 and frame_workers(cpu_count=3) == 1 and frame_workers(cpu_count=1) == 1
        before = torch.get_num_threads()
        try:
            assert sync_library_threads() == frame_workers() == torch.get_num_threads()
        finally:
            torch.set_num_threads(before)
    finally:
        beside.kill()
        beside.wait()
    assert running_steps(tmp_path) == 1 and frame_workers(cpu_count=4) == 4
    assert running_steps(tmp_path / "gone") == 1
    monkeypatch.delenv(REGISTRY_VARIABLE)
    assert frame_workers(cpu_count=4) == 3                # the fixed budget again
    torch.set_num_threads(1)
    try:
        assert sync_library_threads() == 3 and torch.get_num_threads() == 1    # no registry: left alone
    finally:
        torch.set_num_threads(before)


def test_per_thread_builds_one_object_a_thread():
    from kneenav_pipeline.lib.frame_pool import per_thread

    built = []
    get = per_thread(lambda: built.append(threading.current_thread().name) or object())
    first = get()
    assert get() is first and len(built) == 1
    seen = map_frames(lambda _: id(get()), range(6), workers=2)
    assert 2 <= len(built) <= 3 and len(set(seen)) == len(built) - 1      # one each for the pool's threads


def test_chunks_are_consecutive_slices_the_last_shorter():
    from kneenav_pipeline.lib.frame_pool import chunks

    assert list(chunks(list(range(7)), 3)) == [[0, 1, 2], [3, 4, 5], [6]]
    assert list(chunks([], 3)) == []
    assert [len(c) for c in chunks(list(range(33)))] == [16, 16, 1]
