"""Shared fixtures: a real Zenoh router as a separate OS process on loopback; and the
real-time lock that lets `make test` run the suite on two pytest-xdist workers.

Real-time lock. Every test that runs real processes and times them (each
`integration` test, and the modules in REALTIME_MODULES) is marked `realtime` at
collection and holds a file lock shared by the run's workers while it runs:

- exclusive (EXCLUSIVE: the tests that assert a rate, a latency or a deadline of
  a second or less): no other real-time test runs beside it, so it shares the
  machine with at most one worker's pure tests, as with the serial suite;
- shared (the rest: whole-system runs that assert outcomes, such as a completed
  demo with 0 collisions, counted rejects, a track error, memory): two of them
  may run at once. Their margins were set and met on the shared 2-core
  development machine at load averages of 3 to 21.

Pure tests take no lock. Without xdist (one process) the lock is not taken.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from sapcope.launcher import free_port, port_open

REPO = Path(__file__).resolve().parents[1]
# Not marked `integration`, but they time real threads, sockets or processes: the delay proxy's
# added latency, a video file / MJPEG stream played at its rate and failed within 2 s, the
# launcher's SIGKILL escalation within 3 s, a demo's clients alive within 2 s of their router.
REALTIME_MODULES = frozenset({"test_bridge_delay_proxy", "test_edge_capture", "test_deploy_launcher",
                              "test_deploy_wait"})
# Real-time tests that run alone (module, or module::test): rates, latencies, deadlines.
EXCLUSIVE = frozenset({
    *REALTIME_MODULES,
    "test_edge_real_node",  # >= 4 Hz for 20 s; a killed stream failed within 2 s
    "test_bridge_process",  # RobotState at 16-24 Hz, WorldTruth at 20-40 Hz, stopped within watchdog + ramp
    "test_bridge_separation_process",  # the bed stops with margin before a person
    "test_cl_integration",  # tracks within 0.30 m with one node delayed: latency-sensitive
    "test_recorder",  # replayed spacing 20 +- 5 ms, age < 200 ms
    "test_recorder_view",  # a SceneUpdate within 1 s
    "test_recorder_tools",  # status rates
    "test_schemas_bus",  # delivery within 1 s
    "test_system_coverage",  # creep within loss detection + plan + ramp + 0.5 s
    "test_system_faults::test_central_loss_stops_the_bed_and_restart_resumes",  # stop within bound + 0.1 s
})


def _is_exclusive(item: pytest.Item) -> bool:
    module = item.module.__name__.rsplit(".", 1)[-1]
    return module in EXCLUSIVE or f"{module}::{item.originalname}" in EXCLUSIVE


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every real-time test `realtime(exclusive=...)` (module docstring)."""
    for item in items:
        if not isinstance(item, pytest.Function):
            continue
        module = item.module.__name__.rsplit(".", 1)[-1]
        if item.get_closest_marker("integration") is not None or module in REALTIME_MODULES:
            item.add_marker(pytest.mark.realtime(exclusive=_is_exclusive(item)))


@pytest.fixture(autouse=True)
def _realtime_lock(request: pytest.FixtureRequest) -> Iterator[None]:
    """Hold the run's real-time lock (exclusive or shared) while a `realtime` test runs under xdist."""
    mark = request.node.get_closest_marker("realtime")
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if mark is None or run is None:
        yield
        return
    with open(Path(tempfile.gettempdir()) / f"sapcope-realtime-{run}.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX if mark.kwargs["exclusive"] else fcntl.LOCK_SH)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def wait_port(port: int, timeout: float = 15.0) -> None:
    import time

    deadline = time.monotonic() + timeout
    while not port_open(port):
        if time.monotonic() > deadline:
            raise TimeoutError(f"router on port {port} not up after {timeout} s")
        time.sleep(0.05)


@pytest.fixture
def router() -> Iterator[str]:
    """Endpoint of a fresh `sapcope router` process (killed after the test)."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sapcope.cli", "router", "--listen", endpoint],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO,
    )
    try:
        wait_port(port)
        yield endpoint
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
