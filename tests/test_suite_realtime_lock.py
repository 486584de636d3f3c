"""The suite's own rule for running on two workers (tests/conftest.py): every test that
starts real processes and times them is marked `realtime` and so holds the run's
real-time lock; the ones that assert a rate, a latency or a deadline hold it alone.
Checked over the tests collected with this one (the whole suite under `make test`)."""

from __future__ import annotations

import inspect

import pytest

# What in a test function's source means it drives a real system or real-time processes.
SYSTEM_MARKS = ("LocalSystem(", '"demo"', "Launcher(", "bench_zenoh_memory")


def _exclusive(item: pytest.Item) -> bool | None:
    """True / False for a `realtime` test holding the real-time lock alone / shared; None if it takes none."""
    mark = item.get_closest_marker("realtime")
    return None if mark is None else mark.kwargs["level"] != "shared"


def test_every_real_process_test_collected_holds_the_realtime_lock(request: pytest.FixtureRequest) -> None:
    items = [i for i in request.session.items if isinstance(i, pytest.Function) and i.module.__name__ != __name__]
    loose = []
    for item in items:
        drives = item.get_closest_marker("integration") is not None or "router" in item.fixturenames \
            or any(m in inspect.getsource(item.function) for m in SYSTEM_MARKS)
        if drives and _exclusive(item) is None:
            loose.append(item.nodeid)
    assert not loose, f"real-process tests without the real-time lock: {loose[:10]}"


def test_deadline_tests_hold_it_alone_outcome_tests_shared(request: pytest.FixtureRequest) -> None:
    by_id = {i.nodeid.split("::", 1)[1].split("[")[0]: i for i in request.session.items if isinstance(i, pytest.Function)}
    expect = {"test_central_loss_stops_the_bed_and_restart_resumes": True,  # stop within watchdog + ramp + 0.1 s
              "test_edge_node_silent_then_killed_the_bed_creeps_through_its_area": True,
              "test_demo_completes_the_6_person_scenario": False,  # completes with 0 collisions
              "test_flood_and_edge_loss": False,
              "test_frame_age_with_and_without_the_grab_thread": True}
    for name, exclusive in expect.items():
        if name in by_id:  # collected in this run
            assert _exclusive(by_id[name]) is exclusive, name


def test_tens_of_ms_bounds_run_alone(request: pytest.FixtureRequest) -> None:
    for item in request.session.items:
        if item.nodeid.startswith("tests/test_edge_capture.py::"):
            assert item.get_closest_marker("realtime").kwargs["level"] == "alone", item.nodeid


def test_a_pure_test_takes_no_lock(request: pytest.FixtureRequest) -> None:
    """The hook marks by rule, not everything: a pure test stays free to run beside anything."""
    assert _exclusive(request.node) is None
