"""Shared fixtures: a real Zenoh router as a separate OS process on loopback; and the
real-time locks and work chains that let `make test` run the suite on two pytest-xdist
workers (`-n 2 --dist loadgroup`) without two timing tests disturbing each other.

Real-time levels. Every test that runs real processes and times them (each
`integration` test, and the modules in REALTIME_MODULES) is marked
`realtime(level=...)` at collection and holds the run's file locks while it runs:

- "alone" (ALONE: bounds of tens of milliseconds on a frame's age, a proxy's
  added latency, a replay's spacing): nothing else runs beside it;
- "exclusive" (EXCLUSIVE: a rate, a latency or a deadline of a second or so):
  no other real-time test runs beside it, at most one pure test, as on a
  machine with one other busy core;
- "shared" (the rest: whole-system runs that assert outcomes, such as a
  completed demo with 0 collisions, counted rejects, a track error, memory):
  two may run at once; their margins were set and met on the shared 2-core
  development machine at load averages of 3 to 21.

Two flocks implement it, always taken in the same order (no deadlock): the CPU
lock (exclusive for "alone", shared by every other test) and the real-time lock
(exclusive for "alone" and "exclusive", shared for "shared"). Without xdist
(one process) no lock is taken and the order of the tests is the file order.

Work chains (under xdist only). The shared tests are split over two xdist groups
by their measured cost (COST_S), longest first, so the two workers first run them
in pairs; the exclusive ones follow on chain "a" while chain "b" takes the long
pure tests; the remaining pure tests go to whichever worker is free.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest

from sapcope.launcher import free_port, port_open

REPO = Path(__file__).resolve().parents[1]
# Not marked `integration`, but they time real threads, sockets or processes: the delay proxy's
# added latency, a video file / MJPEG stream played at its rate and failed within 2 s, the
# launcher's SIGKILL escalation within 3 s, a demo's clients alive within 2 s of their router.
REALTIME_MODULES = frozenset({"test_bridge_delay_proxy", "test_edge_capture", "test_deploy_launcher",
                              "test_deploy_wait"})
# Real-time tests that run with nothing beside them (module, or module::test).
ALONE = frozenset({
    "test_edge_capture",  # frame age p99 <= 1/25 s + decode + take (~48 ms), 25 fps for 2 s
    "test_bridge_delay_proxy::test_proxy_adds_the_configured_latency",  # median 80 +- 20 ms
    "test_bridge_delay_proxy::test_zenoh_session_through_the_proxy_keeps_working_and_is_delayed",
    "test_recorder::test_replay_keeps_spacing_and_rebases_stamps_or_sends_the_recorded_bytes",  # 20 +- 5 ms
})
# Real-time tests that run beside no other real-time test (module, or module::test).
EXCLUSIVE = frozenset({
    *REALTIME_MODULES,
    "test_edge_real_node",  # >= 4 Hz for 20 s; a killed stream failed within 2 s
    "test_bridge_process",  # RobotState at 16-24 Hz, WorldTruth at 20-40 Hz, stopped within watchdog + ramp
    "test_bridge_separation_process",  # the bed stops with margin before a person
    "test_cl_integration",  # tracks within 0.30 m with one node delayed: latency-sensitive
    "test_recorder",  # replayed message ages < 200 ms
    "test_recorder_view",  # a SceneUpdate within 1 s
    "test_recorder_tools",  # status rates
    "test_schemas_bus",  # delivery within 1 s
    "test_system_coverage",  # creep within loss detection + plan + ramp + 0.5 s
    "test_system_faults::test_central_loss_stops_the_bed_and_restart_resumes",  # stop within bound + 0.1 s
})
# Wall seconds of the long tests (one `-n 2` run at load average ~11, 2026-12-21), for the chains;
# a shared test not listed counts SHARED_DEFAULT_S, a pure test not listed is left to the scheduler.
COST_S = {
    "test_system_demo::test_demo_with_delayed_edge_links_completes_safely": 112.0,
    "test_system_replay_demo::test_demo_on_a_blind_replay_has_no_avoidable_contact": 97.0,
    "test_system_record::test_replayed_detections_give_a_fresh_central_the_live_track_error": 76.0,
    "test_system_demo::test_demo_completes_the_6_person_scenario": 71.0,
    "test_bus_trust_probes::test_probes_on_a_running_demo": 60.0,
    "test_deploy_zenoh_memory::test_rss_flat_over_50_reconnecting_publishers": 58.0,
    "test_deploy_acl_system::test_system_runs_under_the_deployed_tls_acl": 28.0,
    "test_system_faults::test_flood_and_edge_loss": 25.0,
    "test_deploy_zenoh_memory::test_control_shared_memory_on_grows": 16.0,
    "test_paper_experiments::test_bench_perception_not_walking_and_mismatched_detector": 231.0,
    "test_deploy_systemd::test_every_unit_starts_as_systemd_expands_it": 55.0,
    "test_deploy_systemd::test_every_unit_starts_with_code_cache_and_home_read_only": 49.0,
    "test_paper_experiments::test_bench_delay_on_recorded_walkers": 44.0,
    "test_edge_mle::test_mle_cost_no_higher_than_scipy_least_squares_from_the_same_start": 42.0,
    "test_cl_tracking::test_80ms_clock_offset_is_estimated_and_compensated": 33.0,
    "test_paper_experiments::test_pareto_scales_only_the_methods_field_weight": 19.0,
    "test_edge_calibration::test_calibrate_cli_writes_the_site_and_an_overlay": 19.0,
    "test_planning_recovery::test_wedged_bed_backs_out_and_reaches_the_goal": 18.0,
}
SHARED_DEFAULT_S = 30.0
# mean wall seconds of an exclusive / alone test in that run (~420 s over 47 tests)
TIMED_DEFAULT_S = 9.0


def _key(item: pytest.Item) -> tuple[str, str]:
    module = item.module.__name__.rsplit(".", 1)[-1]
    return module, f"{module}::{item.originalname}"


def _level(item: pytest.Item) -> str | None:
    """The real-time level of a test (module docstring), None for a pure test."""
    module, name = _key(item)
    if item.get_closest_marker("integration") is None and module not in REALTIME_MODULES:
        return None
    if module in ALONE or name in ALONE:
        return "alone"
    return "exclusive" if module in EXCLUSIVE or name in EXCLUSIVE else "shared"


def _chains(items: list[pytest.Item], levels: dict[pytest.Item, str | None]) -> list[pytest.Item]:
    """Put the real-time and the long pure tests into xdist groups "a" / "b" (module docstring);
    return the items in the order the chains run them, then the rest in file order."""
    load = {"realtime-a": 0.0, "realtime-b": 0.0}

    def cost(item: pytest.Item) -> float:
        default = {"shared": SHARED_DEFAULT_S, "exclusive": TIMED_DEFAULT_S, "alone": TIMED_DEFAULT_S}
        return COST_S.get(_key(item)[1], default.get(levels[item], 0.0))

    def add(item: pytest.Item, chain: str | None = None) -> None:
        chain = chain or min(load, key=load.get)
        load[chain] += cost(item)
        item.add_marker(pytest.mark.xdist_group(chain))

    alone = [i for i in items if levels[i] == "alone"]
    shared = sorted((i for i in items if levels[i] == "shared"), key=cost, reverse=True)
    timed = [i for i in items if levels[i] == "exclusive"]
    long_pure = sorted((i for i in items if levels[i] is None and _key(i)[1] in COST_S), key=cost, reverse=True)
    # chain b opens with one short pure test, so chain a's "alone" tests get the CPU lock first
    head = next((i for i in items if levels[i] is None and _key(i)[1] not in COST_S), None)
    for item in ([head] if head is not None else []):
        add(item, "realtime-b")
    for item in alone:
        add(item, "realtime-a")
    for item in shared:
        add(item)
    for item in timed:
        add(item, "realtime-a")
    for item in long_pure:
        add(item)
    chained = [*([head] if head is not None else []), *alone, *shared, *timed, *long_pure]
    ids = {id(i) for i in chained}
    return chained + [i for i in items if id(i) not in ids]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every real-time test `realtime(level=...)`; under xdist, build the two chains."""
    functions = [i for i in items if isinstance(i, pytest.Function)]
    levels = {i: _level(i) for i in functions}
    for item, level in levels.items():
        if level is not None:
            item.add_marker(pytest.mark.realtime(level=level))
    if os.environ.get("PYTEST_XDIST_WORKER") and len(functions) == len(items):
        items[:] = _chains(items, levels)


def _flock(stack: ExitStack, path: Path, exclusive: bool) -> None:
    lock = stack.enter_context(open(path, "a"))
    fcntl.flock(lock, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
    stack.callback(fcntl.flock, lock, fcntl.LOCK_UN)


def _lock_path(run: str, name: str) -> Path:
    return Path(tempfile.gettempdir()) / f"sapcope-{run}.{name}.lock"


# The CPU lock held exclusively by this worker across consecutive "alone" tests (released by
# pytest_runtest_teardown when the next test is not "alone"), so the other worker cannot slip a
# test in between two of them.
_ALONE_HELD: list[ExitStack] = []


def _level_of(item: pytest.Item | None) -> str | None:
    mark = None if item is None else item.get_closest_marker("realtime")
    return None if mark is None else mark.kwargs["level"]


@pytest.fixture(autouse=True)
def _realtime_lock(request: pytest.FixtureRequest) -> Iterator[None]:
    """Hold the run's CPU and real-time locks for this test's level (module docstring), under xdist."""
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if run is None:
        yield
        return
    level = _level_of(request.node)
    with ExitStack() as stack:
        if level == "alone":
            if not _ALONE_HELD:
                _ALONE_HELD.append(ExitStack())
                _flock(_ALONE_HELD[0], _lock_path(run, "cpu"), True)
        else:
            _flock(stack, _lock_path(run, "cpu"), False)
        if level is not None:
            _flock(stack, _lock_path(run, "realtime"), level != "shared")
        yield


@pytest.hookimpl(trylast=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None) -> None:
    if _ALONE_HELD and _level_of(nextitem) != "alone":
        _ALONE_HELD.pop().close()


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
