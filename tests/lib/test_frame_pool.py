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
