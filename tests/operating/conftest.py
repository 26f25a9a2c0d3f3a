"""Running ``kneenav ui`` (the Dagster webserver and daemon) on a temporary data root, bounded in time."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.conftest import kneenav_env

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    """Where screenshots and UI logs go (``$KNEENAV_TEST_ARTIFACTS``, default ``test-artifacts/``)."""
    d = Path(os.environ.get("KNEENAV_TEST_ARTIFACTS", REPO / "test-artifacts"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def kneenav_ui(root: Path, log_path: Path, preset: str = "ci", timeout_s: float = 180.0, **env):
    """Start ``kneenav --data ROOT ui`` on a free port; yield its base URL; stop it (SIGTERM, then kill)."""
    port = free_port()
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "kneenav_pipeline", "--data", str(root), "ui", "--port", str(port),
                             "--preset", preset], stdout=log, stderr=subprocess.STDOUT, env=kneenav_env(**env),
                            cwd=REPO, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"kneenav ui exited with {proc.returncode}; log {log_path}")
            try:
                with urllib.request.urlopen(base + "/server_info", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the Dagster UI did not answer within {timeout_s} s; log {log_path}")
            time.sleep(1)
        yield base
    finally:
        proc.send_signal(signal.SIGTERM)        # kneenav ui stops dagster dev and its children
        try:
            proc.wait(timeout=40)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()


def wait_for(predicate, timeout_s: float, what: str, every_s: float = 2.0):
    """Poll ``predicate()`` until it returns something truthy; fail naming ``what`` on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every_s)
    pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")


def run_failure(instance, run_id: str) -> str:
    """The failed steps of a run with their innermost error, for an assertion message."""
    from dagster import DagsterEventType

    lines = []
    for rec in instance.get_records_for_run(run_id, of_type=DagsterEventType.STEP_FAILURE).records:
        ev = rec.event_log_entry.dagster_event
        err = ev.event_specific_data.error
        while err is not None and err.cause is not None:
            err = err.cause
        lines.append(f"{ev.step_key}: {err.message.strip() if err else '?'}")
    return "; ".join(lines) or "no step failed (run-level failure)"
