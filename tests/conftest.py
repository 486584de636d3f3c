"""Shared fixtures: a real Zenoh router as a separate OS process on loopback.

And the real-time group: `make test` runs the suite on two pytest-xdist workers
(`-n 2 --dist loadgroup`). Tests that assert rates, latencies or deadlines of
real processes (every `integration` test, plus the modules in REALTIME_MODULES)
all go to one worker, one after the other, as in a serial run; the other
worker runs the rest (pure cores, config, subprocess CLI checks). So at most
one real system runs at a time, beside one worker's worth of unit tests.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from sapcope.launcher import free_port, port_open

REPO = Path(__file__).resolve().parents[1]
# The xdist group (one worker, serial) of the tests whose assertions are timing-sensitive.
REALTIME_GROUP = "realtime"
# Not marked `integration` (no whole system), but they time real threads, sockets or processes:
# the delay proxy's added latency, a video file / MJPEG stream played at its rate and failed within
# 2 s, the launcher's SIGKILL escalation within 3 s.
REALTIME_MODULES = frozenset({"test_bridge_delay_proxy", "test_edge_capture", "test_deploy_launcher"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Put every real-time test into the one xdist group (a no-op without `--dist loadgroup`)."""
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module is not None else ""
        if item.get_closest_marker("integration") is not None or module in REALTIME_MODULES:
            item.add_marker(pytest.mark.xdist_group(REALTIME_GROUP))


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
