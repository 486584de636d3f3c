"""Coverage is part of safety, with real processes: an edge node silent, then killed, mid-run.

The whole system (router, bridge, two edge nodes, central layer, world) runs
the 2p scenario; once the bed drives, isn1 (the only node that sees the start
of corridor A) is first frozen (SIGSTOP: its liveliness token stays, its data
stops: silent past `[central] node_timeout_s`), then resumed, then SIGKILLed.
Whenever isn1 is lost, the bed's path runs through space no live node sees:
after the cap has had time to act (loss detection + one plan + the ramp from
the speed at the loss to creep at the wheel rate limit) the bed's speed stays
at or below the configured creep speed while its footprint is in the lost
node's area, it still makes progress, and the central layer's Health counts
the creep time. Resumed, the node's area is seen again and the bed leaves
creep speed.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from central_layer.coverage import CoverageMap
from sapcope.system import LocalSystem
from schemas.geometry import footprint_border_points, to_world
from tests.conftest import REPO

pytestmark = pytest.mark.integration
SITE = REPO / "deploy" / "site.toml"


def _speed(state) -> float:
    return float(np.max(np.abs(state.commanded[:2])))


def _states_since(system: LocalSystem, t0: float) -> list:
    with system.rec.lock:
        return [(t, s) for t, s in system.rec.states if t >= t0]


def _wait_speed_above(system: LocalSystem, speed: float, timeout: float, what: str) -> float:
    start = time.monotonic()
    while time.monotonic() < start + timeout:
        system.poll()
        states = _states_since(system, time.monotonic() - 0.3)
        if len(states) >= 3 and all(_speed(s) >= speed for _, s in states):
            return time.monotonic() - start
        time.sleep(0.05)
    raise AssertionError(f"{what}: the bed never drove at {speed} m/s within {timeout} s "
                         f"(logs: {system.launcher.log_dir})")


def _check_creep(system: LocalSystem, lost_at: float, v_lost: float, detect_s: float, window_s: float,
                 label: str) -> dict:
    """Run for window_s after losing isn1 at lost_at, then check the creep (module docstring)."""
    site = system.site
    cfg, robot = site.central.coverage, site.robot
    system.run_for(window_s, until_done=False)
    cmap = CoverageMap.from_site(site)
    body = footprint_border_points(robot.length_m, robot.width_m, cmap.cell)
    wheel_rate = min(site.bridge.rate_limit[:2])
    # loss detection + one plan period + the bridge's ramp + 20 Hz state sampling,
    # + 0.5 s for scheduling on a loaded machine (measured: up to 0.34 s of it used)
    settle = detect_s + 1.5 / site.central.planner_rate_hz + (v_lost - cfg.creep_mps) / wheel_rate + 0.1 + 0.5
    after = [(t, s) for t, s in _states_since(system, lost_at) if t <= lost_at + window_s]
    in_lost_area = [(t, s) for t, s in after
                    if not cmap.covered(to_world(np.asarray(s.pose), body), {"isn2"}).all()]
    settled = [(t, s) for t, s in in_lost_area if t >= lost_at + settle]
    reached = next((t for t, s in after if _speed(s) <= cfg.creep_mps + 1e-9), None)
    commanded = np.array([_speed(s) for _, s in settled])
    measured = np.array([float(np.max(np.abs(s.wheel_speed))) for _, s in settled])
    travelled = float(np.hypot(*(settled[-1][1].pose[:2] - settled[0][1].pose[:2]))) if settled else 0.0
    central = system.health("central")
    print(f"\nisn1 {label} at {v_lost:.2f} m/s: commanded <= creep {cfg.creep_mps} m/s after "
          f"{(reached - lost_at) if reached else float('nan'):.2f} s (allowed {settle:.2f} s); in the lost area "
          f"afterwards: {len(settled)} states, commanded max {commanded.max():.3f} m/s, measured max "
          f"{measured.max():.3f} m/s, travelled {travelled:.2f} m; central "
          f"{ {k: v for k, v in central.counters.items() if k.startswith('coverage_')} }, "
          f"path {central.detail.get('coverage_path')}, isn1 {central.detail.get('node/isn1')}")
    assert reached is not None and reached - lost_at <= settle
    assert len(in_lost_area) == len(after), "the bed left isn1's own area: the test would prove nothing"
    assert len(settled) >= 10 * window_s // 2
    assert np.all(commanded <= cfg.creep_mps + 1e-9)
    assert np.all(measured <= cfg.creep_mps + 0.03)  # plant noise
    assert travelled > 0.2 * window_s / 5, "the bed stopped instead of creeping"
    assert central.detail["coverage_path"] == "uncovered"
    return dict(central.counters), dict(central.detail)


def test_edge_node_silent_then_killed_the_bed_creeps_through_its_area(tmp_path: Path) -> None:
    with LocalSystem(SITE, scenario="2p", run_dir=tmp_path) as system:
        site = system.site
        cfg = site.central.coverage
        system.start()
        _wait_speed_above(system, 0.3, 40, "start")
        pgid = system.launcher.pids()["edge-isn1"]  # the launcher starts each process as its group leader

        # silent: frozen, its liveliness token stays; lost after node_timeout_s without data
        v_lost = _speed(_states_since(system, 0.0)[-1][1])
        os.killpg(pgid, signal.SIGSTOP)
        frozen = time.monotonic()
        try:
            counters, detail = _check_creep(system, frozen, v_lost, site.central.node_timeout_s + 0.1, 4.0 + 1.0,
                                            "silent")
            assert detail["node/isn1"] == "silent" and counters["coverage_creep_ms"] >= 2500
        finally:
            os.killpg(pgid, signal.SIGCONT)
        back = _wait_speed_above(system, cfg.creep_mps + 0.1, 20, "isn1 resumed")
        print(f"isn1 resumed: above creep again after {back:.1f} s")

        # killed: its token goes with its link at once
        v_lost = _speed(_states_since(system, 0.0)[-1][1])
        assert v_lost > cfg.creep_mps + 0.1
        system.kill("edge-isn1")
        killed = time.monotonic()
        counters2, detail = _check_creep(system, killed, v_lost, 0.1, 4.0, "killed")
        assert detail["node/isn1"] == "gone"
        assert counters2["coverage_creep_ms"] >= counters["coverage_creep_ms"] + 2500
