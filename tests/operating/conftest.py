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


def _instance(root: Path):
    from dagster import DagsterInstance
    from dagster._core.instance.ref import InstanceRef

    return DagsterInstance.from_ref(InstanceRef.from_dir(str(root / ".dagster")))


@contextlib.contextmanager
def kneenav_dagster(root: Path, verb: str, log_path: Path, preset: str = "ci", timeout_s: float = 180.0, **env):
    """Start ``kneenav --data ROOT ui`` (webserver + daemon, on a free port) or ``... daemon``; wait
    until it answers (the webserver's /server_info, or the daemon's heartbeat in the instance);
    yield (base URL or None, the root's DagsterInstance); stop it with SIGTERM (then SIGKILL)."""
    port = free_port()
    args = ["ui", "--port", str(port)] if verb == "ui" else ["daemon"]
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "kneenav_pipeline", "--data", str(root), *args,
                             "--preset", preset], stdout=log, stderr=subprocess.STDOUT, env=kneenav_env(**env),
                            cwd=REPO, start_new_session=True)
    base = f"http://127.0.0.1:{port}" if verb == "ui" else None
    instance = _instance(root)

    def ready() -> bool:
        if base is None:
            return bool(instance.get_daemon_heartbeats())
        try:
            with urllib.request.urlopen(base + "/server_info", timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    try:
        deadline = time.monotonic() + timeout_s
        while not ready():
            if proc.poll() is not None:
                raise RuntimeError(f"kneenav {verb} exited with {proc.returncode}; log {log_path}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"kneenav {verb} was not up within {timeout_s} s; log {log_path}")
            time.sleep(1)
        yield base, instance
    finally:
        proc.send_signal(signal.SIGTERM)        # kneenav stops the dagster process group it started
        try:
            proc.wait(timeout=40)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
        instance.dispose()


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
