"""Fuzzing the recording reader (hypothesis, bounded): damaged .bag and .db3 files either read, or
raise the reader's own RecordingError with one line naming the file; never another exception, and
never a hang (each example has a wall-clock alarm).

``KNEENAV_FUZZ_EXAMPLES`` sets the examples per format (default 60; CI runs the default, derandomized
so a failure reproduces).
"""

from __future__ import annotations

import os
import signal
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kneenav_pipeline.lib.recording import RecordingError, open_recording
from tests.recordings import tiny_bag as write_tiny_bag
from tests.sim.conftest import sim_db3_trailer  # noqa: F401  (session fixture)

EXAMPLES = int(os.environ.get("KNEENAV_FUZZ_EXAMPLES", "60"))
HANG_S = 20


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang(f"the reader took more than {HANG_S} s")


@st.composite
def damage(draw, size: int):
    """A list of edits to a file of ``size`` bytes: cuts, flipped bytes, zeroed or duplicated runs."""
    edits = []
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["cut", "flip", "zero", "duplicate", "junk"]))
        at = draw(st.integers(0, size - 1))
        n = draw(st.integers(1, 4096))
        edits.append((kind, at, n, draw(st.integers(1, 255))))
    return edits


def apply(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for kind, at, n, byte in edits:
        at = min(at, max(len(b) - 1, 0))
        if kind == "cut":
            del b[at:]
        elif kind == "flip":
            for k in range(at, min(at + max(n // 256, 1), len(b))):
                b[k] ^= byte
        elif kind == "zero":
            b[at: at + n] = bytes(len(b[at: at + n]))
        elif kind == "duplicate":
            b[at:at] = b[at: at + n]
        else:
            b[at:at] = np.random.default_rng(byte).integers(0, 256, n, dtype=np.uint8).tobytes()
    return bytes(b)


def read_everything(path: Path) -> int:
    """Open, list the streams and decode every frame; returns the frames read."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")            # TruncatedRecordingWarning is expected here
        with open_recording(path) as rec:
            rec.metadata_table()
            n = sum(1 for _ in rec.iter_color()) + sum(1 for _ in rec.iter_depth())
    return n


def _fuzz(original: Path, work: Path, edits) -> None:
    work.write_bytes(apply(original.read_bytes(), edits))
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(HANG_S)
    try:
        read_everything(work)
    except RecordingError as e:
        text = str(e)
        assert str(work) in text and "\n" not in text, text
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory) -> Path:
    return write_tiny_bag(tmp_path_factory.mktemp("fuzz") / "tiny.bag", n=6)


def test_fuzzed_bag_reads_or_fails_with_the_reader_error(tiny_bag, tmp_path_factory):
    work = tmp_path_factory.mktemp("fuzz_bag") / "damaged.bag"
    assert read_everything(tiny_bag) == 12

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(edits=damage(tiny_bag.stat().st_size))
    def run(edits):
        _fuzz(tiny_bag, work, edits)

    run()


def test_fuzzed_db3_reads_or_fails_with_the_reader_error(sim_db3_trailer, tmp_path_factory):  # noqa: F811
    original = Path(sim_db3_trailer[1]["recording"])
    work = tmp_path_factory.mktemp("fuzz_db3") / "damaged.db3"

    @settings(max_examples=max(EXAMPLES // 3, 5), deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(edits=damage(original.stat().st_size))
    def run(edits):
        _fuzz(original, work, edits)

    run()
