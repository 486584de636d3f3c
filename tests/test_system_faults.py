"""Fault tests of the whole system: every process a real OS process over Zenoh.

- a flood of malformed and unauthorised commands on the command key: the
  bridge ignores them, counts them and keeps the bed within its limits;
- an edge node killed mid-run: tracks continue from the other node, planning
  goes on;
- the central layer killed mid-run: the bridge's commanded speed reaches 0
  within watchdog timeout + ramp time (measured and printed); restarted, the
  run resumes.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from schemas import keys
from schemas.bus import zenoh_config
from schemas.codec import encode
from schemas.messages import Header, PlanCommand
from sapcope.system import LocalSystem
from tests.conftest import REPO

pytestmark = pytest.mark.integration
SITE = REPO / "deploy" / "site.toml"


def _speed(state) -> float:
    return float(np.max(np.abs(state.commanded[:2])))


def _wait_moving(system: LocalSystem, speed: float, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        system.poll()
        with system.rec.lock:
            states = list(system.rec.states[-5:])
        if states and all(_speed(s) >= speed for _, s in states):
            return
        time.sleep(0.05)
    raise AssertionError(f"the bed never reached {speed} m/s within {timeout} s (logs: {system.launcher.log_dir})")


def _states_since(system: LocalSystem, t0: float) -> list:
    with system.rec.lock:
        return [(t, s) for t, s in system.rec.states if t >= t0]


def test_flood_and_edge_loss(tmp_path: Path) -> None:
    with LocalSystem(SITE, scenario="4p", run_dir=tmp_path) as system:
        system.start()
        _wait_moving(system, 0.2, timeout=40)
        site, robot = system.site, system.site.bridge.robot_id
        limits = np.array(site.bridge.abs_limit)
        now = time.time_ns()
        rogue_plan = PlanCommand(
            header=Header(capture_ns=now), robot_id=robot, u0=np.array([0.7, -0.7, 1.5, -1.5]),
            u_seq=np.zeros((10, 4)), x_pred=np.zeros((21, 3)), plan_ns=now, valid_until_ns=now + 10**9,
        )
        with zenoh.open(zenoh_config(site.zenoh.model_copy(update={"connect": (system.router_endpoint,)}))) as rogue:
            pub = rogue.declare_publisher(keys.command(site.site, robot))
            for i in range(500):
                pub.put(b"\x93\x01\x02" if i % 2 else bytes(range(i % 200)))
                stamp = time.time_ns()
                pub.put(encode(rogue_plan.model_copy(update={"plan_ns": stamp, "valid_until_ns": stamp + 10**9}),
                               source="rogue", seq=i + 1, send_ns=stamp))
                if i % 50 == 0:
                    system.poll()
                time.sleep(0.002)
        flood_end = time.monotonic()
        system.run_for(2.5, until_done=False)
        bridge = system.health("bridge")
        assert bridge is not None
        print("bridge rejected:", dict(bridge.rejected), "counters:", dict(bridge.counters))
        assert sum(v for k, v in bridge.rejected.items() if k != "unauthorised_source") >= 500
        # LocalSystem signs the CL's commands: the rogue's (unsigned) never get past the signature check
        assert bridge.rejected.get("unsigned", 0) + bridge.rejected.get("unauthorised_source", 0) >= 500
        for _, state in system.rec.states:
            assert np.all(np.abs(state.commanded) <= limits + 1e-9)
        assert _speed(_states_since(system, flood_end)[-1][1]) > 0.05, "the bed should still be driven by the CL"

        # an edge node dies: the other keeps the tracks alive and the planner going
        system.kill("edge-isn1")
        killed = time.monotonic()
        system.run_for(5.0, until_done=False)
        with system.rec.lock:
            tracks_after = [t for t, m in system.rec.tracks if t > killed + 1.0]
            seqs = [s.last_cmd_seq for t, s in system.rec.states if t > killed + 1.0]
        assert len(tracks_after) >= 30, f"only {len(tracks_after)} Tracks messages in 4 s after losing isn1"
        assert seqs and seqs[-1] > seqs[0] + 20, "planning stopped after an edge node was lost"
        assert system.launcher.procs["central"].alive()


def test_central_loss_stops_the_bed_and_restart_resumes(tmp_path: Path) -> None:
    with LocalSystem(SITE, scenario="2p", run_dir=tmp_path) as system:
        system.start()
        _wait_moving(system, 0.3, timeout=40)
        cfg = system.site.bridge
        speed_at_kill = _speed(system.rec.states[-1][1])
        system.kill("central")
        killed = time.monotonic()
        bound = cfg.watchdog_timeout_s + speed_at_kill / cfg.stop_decel_mps2
        system.run_for(bound + 3.0, until_done=False)
        stopped = next((t for t, s in _states_since(system, killed) if _speed(s) <= 1e-6), None)
        assert stopped is not None, "the bed was never brought to a stop"
        elapsed = stopped - killed
        print(f"central killed at {speed_at_kill:.2f} m/s: commanded speed 0 after {elapsed:.3f} s "
              f"(bound watchdog {cfg.watchdog_timeout_s} s + ramp {speed_at_kill / cfg.stop_decel_mps2:.2f} s "
              f"= {bound:.2f} s, + 0.1 s for the 20 Hz state stream)")
        assert elapsed <= bound + 0.1
        speeds = [_speed(s) for _, s in _states_since(system, killed)]
        assert all(b <= a + 1e-6 for a, b in zip(speeds, speeds[1:])), "the stop ramp must not speed up"

        system.restart("central")
        restarted = time.monotonic()
        _wait_moving(system, 0.2, timeout=40)
        print(f"central restarted: the bed moves again after {time.monotonic() - restarted:.1f} s")
