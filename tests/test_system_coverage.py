"""Coverage is part of safety, with real processes: an edge node killed mid-run.

The whole system (router, bridge, two edge nodes, central layer, world) runs
the 2p scenario; once the bed drives, isn1 (the only node that sees the start
of corridor A) is SIGKILLed. From then on the bed's path runs through space no
live node sees: after the cap has had time to act (loss detection + one plan +
the ramp from the speed at the kill to creep at the wheel rate limit) the
bed's speed stays at or below the configured creep speed while its footprint
is in the lost node's area, it still makes progress, and the central layer's
Health counts the creep time. Restarted, the node's area is seen again and
the bed leaves creep speed.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from central_layer.coverage import CoverageMap
from central_layer.planning.geometry import footprint_border_points, to_world
from sapcope.system import LocalSystem
from tests.conftest import REPO

pytestmark = pytest.mark.integration
SITE = REPO / "deploy" / "site.toml"


def _speed(state) -> float:
    return float(np.max(np.abs(state.commanded[:2])))


def _states_since(system: LocalSystem, t0: float) -> list:
    with system.rec.lock:
        return [(t, s) for t, s in system.rec.states if t >= t0]


def test_edge_node_killed_the_bed_creeps_through_its_area(tmp_path: Path) -> None:
    with LocalSystem(SITE, scenario="2p", run_dir=tmp_path) as system:
        site = system.site
        cfg, robot = site.central.coverage, site.robot
        system.start()
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            system.poll()
            states = _states_since(system, time.monotonic() - 0.3)
            if states and all(_speed(s) >= 0.3 for _, s in states):
                break
            time.sleep(0.05)
        else:
            raise AssertionError(f"the bed never drove at 0.3 m/s (logs: {system.launcher.log_dir})")
        v_kill = _speed(_states_since(system, 0.0)[-1][1])
        assert v_kill > cfg.creep_mps + 0.1
        system.kill("edge-isn1")
        killed = time.monotonic()
        system.run_for(5.0, until_done=False)
        central = system.health("central")

        cmap = CoverageMap.from_site(site)
        body = footprint_border_points(robot.length_m, robot.width_m, cmap.cell)
        wheel_rate = min(site.bridge.rate_limit[:2])
        # liveliness loss (a link drop: ~ms) + one plan period + the bridge's ramp + 20 Hz state sampling,
        # + 0.25 s for scheduling on a loaded machine (measured: 0.44-0.49 s in all, the bound ~0.8 s)
        settle = 0.1 + 1.5 / site.central.planner_rate_hz + (v_kill - cfg.creep_mps) / wheel_rate + 0.1 + 0.25
        after = _states_since(system, killed)
        in_lost_area = [(t, s) for t, s in after
                        if not cmap.covered(to_world(np.asarray(s.pose), body), {"isn2"}).all()]
        settled = [(t, s) for t, s in in_lost_area if t >= killed + settle]
        reached = next((t for t, s in after if _speed(s) <= cfg.creep_mps + 1e-9), None)
        commanded = np.array([_speed(s) for _, s in settled])
        measured = np.array([float(np.max(np.abs(s.wheel_speed))) for _, s in settled])
        travelled = float(settled[-1][1].pose[0] - settled[0][1].pose[0]) if settled else 0.0
        print(f"\nisn1 killed at {v_kill:.2f} m/s: commanded <= creep {cfg.creep_mps} m/s after "
              f"{(reached - killed) if reached else float('nan'):.2f} s (allowed {settle:.2f} s); in the lost area "
              f"afterwards: {len(settled)} states, commanded max {commanded.max():.3f} m/s, measured max "
              f"{measured.max():.3f} m/s, travelled {travelled:.2f} m; central counters "
              f"{ {k: v for k, v in central.counters.items() if k.startswith('coverage_')} }, "
              f"path {central.detail.get('coverage_path')}")
        assert reached is not None and reached - killed <= settle
        assert len(in_lost_area) == len(after), "the bed left isn1's own area: the test would prove nothing"
        assert len(settled) >= 40
        assert np.all(commanded <= cfg.creep_mps + 1e-9)
        assert np.all(measured <= cfg.creep_mps + 0.03)  # plant noise
        assert travelled > 0.2, "the bed stopped instead of creeping"
        assert central.counters["coverage_creep_ms"] >= 3000 and central.detail["coverage_path"] == "uncovered"
        assert central.detail["node/isn1"] == "gone"

        # the node comes back: its area is seen again and the bed leaves creep speed
        system.restart("edge-isn1")
        restarted = time.monotonic()
        deadline = restarted + 40
        while time.monotonic() < deadline:
            system.poll()
            states = _states_since(system, time.monotonic() - 0.3)
            if states and all(_speed(s) >= cfg.creep_mps + 0.1 for _, s in states):
                break
            time.sleep(0.05)
        else:
            raise AssertionError("the bed stayed at creep speed after isn1 came back")
        print(f"isn1 restarted: above creep again after {time.monotonic() - restarted:.1f} s")
