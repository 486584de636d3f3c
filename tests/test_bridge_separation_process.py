"""The bridge's speed-and-separation monitor as a real process over Zenoh on loopback.

A router, `sapcope bridge` (simulated plant) and a test publisher (its own
process, bus source "cl") that commands the bed straight ahead at 0.5 m/s and
publishes `Tracks`. The planner is absent, so only the bridge can keep the bed
off people:

- a person standing in front of the bed: the bed's measured wheel speed is
  capped as the gap closes and it stops with the configured margin to the
  person's disc, although the command keeps asking for 0.5 m/s;
- the tracks stop while commands go on: the speed falls to creep, then to 0.
"""

from __future__ import annotations

import json
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from sapcope.launcher import Launcher, ProcessSpec, cli, free_port

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
SITE = ROOT / "deploy" / "site.toml"
PY = sys.executable
SPEED = 0.5

# argv: site port speed person_x person_y tracks_for_s
PUBLISHER = textwrap.dedent(
    """
    import sys, time, numpy as np
    from schemas.config.site import load_site
    from schemas.bus import Bus
    from schemas import keys
    from schemas.messages import Header, PlanCommand, Tracks
    site = load_site(sys.argv[1], [f'zenoh.connect=["tcp/127.0.0.1:{sys.argv[2]}"]'])
    speed, px, py, tracks_for = (float(a) for a in sys.argv[3:7])
    people = np.zeros((0, 5)) if px > 1e3 else np.array([[px, py, 0.0, 0.0, 0.0]])
    k = len(people)
    with Bus(site.zenoh, site=site.site, process="central", source="cl") as bus:
        cmd = bus.publisher(keys.command(site.site, "bed1"), PlanCommand)
        trk = bus.publisher(keys.tracks(site.site), Tracks)
        print("publisher running", flush=True)
        t0 = time.monotonic()
        while True:
            now = time.time_ns()
            if time.monotonic() - t0 < tracks_for:
                trk.put(Tracks(header=Header(capture_ns=now), stamp_ns=now, track_id=np.arange(k, dtype=np.int64),
                               track_class=np.zeros(k, np.uint8), state=people,
                               cov=np.tile(np.eye(5) * 0.01, (k, 1, 1)),  # position sigma 0.1 m
                               confirmed=np.ones(k, bool), last_update_ns=np.full(k, now, np.int64)))
            cmd.put(PlanCommand(header=Header(capture_ns=now), robot_id="bed1",
                                u0=np.array([speed, speed, 0.0, 0.0]), u_seq=np.zeros((10, 4)),
                                x_pred=np.zeros((21, 3)), plan_ns=now, valid_until_ns=now + 500_000_000))
            time.sleep(0.05)
    """
)


def connect(port: int) -> str:
    return f'zenoh.connect=["tcp/127.0.0.1:{port}"]'


@pytest.fixture(scope="module")
def router_port(tmp_path_factory):
    port = free_port()
    with Launcher(tmp_path_factory.mktemp("router-logs"), grace_s=3) as launcher:
        launcher.start(ProcessSpec("router", cli("router", "--listen", f"tcp/127.0.0.1:{port}"), ready_port=port,
                                   cwd=ROOT))
        launcher.wait_ready(timeout=30)
        yield port


class States:
    """Test-side bus: the bed's RobotState with receive times."""

    def __init__(self, port: int) -> None:
        from schemas import keys
        from schemas.bus import Bus
        from schemas.config.site import load_site
        from schemas.messages import RobotState

        self.site = load_site(SITE, [connect(port)])
        self.states: list[tuple[float, object]] = []
        self.bus = Bus(self.site.zenoh, site=self.site.site, process="test", source="states").open()
        self.bus.subscriber(keys.robot_state(self.site.site, "bed1"), RobotState,
                            callback=lambda m: self.states.append((time.monotonic(), m)))

    def since(self, t0: float) -> list:
        return [m for t, m in list(self.states) if t >= t0]

    def close(self) -> None:
        self.bus.close()


def _run(router_port, tmp_path, person_x: float, tracks_for_s: float, seconds: float):
    stats = tmp_path / "bridge_stats.json"
    watch = States(router_port)
    try:
        with Launcher(tmp_path / "logs", grace_s=5) as launcher:
            launcher.start(ProcessSpec("bridge", [*cli("bridge"), "--site", SITE, "--set", connect(router_port),
                                                  "--stats-json", stats], ready_log="bridge running", cwd=ROOT))
            launcher.wait_ready(timeout=60)
            launcher.start(ProcessSpec("pub", [PY, "-c", PUBLISHER, SITE, router_port, SPEED, person_x, 0.0,
                                               tracks_for_s], ready_log="publisher running", cwd=ROOT))
            launcher.wait_ready(["pub"], timeout=60)
            t0 = time.monotonic()
            time.sleep(seconds)
            launcher.kill("pub")
            assert launcher.stop("bridge") == 0
        return watch.since(t0), watch.site, json.loads(stats.read_text())
    finally:
        watch.close()


def test_person_in_front_caps_the_measured_speed_and_the_bed_stops_with_margin(router_port, tmp_path):
    from schemas.geometry import rect_point_distance

    # the bed starts at x = 1.5 (front face at 2.8); a person stands 3 m ahead of the front face
    person = np.array([[5.8, 0.0]])
    states, site, stats = _run(router_port, tmp_path, person_x=float(person[0, 0]), tracks_for_s=60, seconds=9.0)
    sep, robot = site.bridge.separation, site.robot
    gap = np.array([rect_point_distance(s.pose, robot.length_m, robot.width_m, person)[0] for s in states])
    gap -= sep.person_radius_m + min(sep.uncertainty_sigmas * 0.1, sep.max_uncertainty_m)  # the tracks' sigma: 0.1 m
    speed = np.array([float(np.max(np.abs(s.wheel_speed))) for s in states])
    print(f"\nperson 3.0 m ahead, command {SPEED} m/s: peak measured speed {speed.max():.2f} m/s, "
          f"final gap {gap[-1]:.3f} m (margin {sep.margin_m} m), final speed {speed[-1]:.3f} m/s, "
          f"interventions {dict((k, v) for k, v in stats['counters'].items() if k.startswith('separation_'))}")
    assert speed.max() > SPEED - 0.1, "the bed never got going"
    # stopped before the person, not short of them by much, and never inside the margin
    assert float(np.max(np.abs(states[-1].commanded[:2]))) < 0.01 and speed[-1] < 0.03
    assert gap.min() >= sep.margin_m - 0.03
    assert gap[-1] < sep.margin_m + 0.1
    assert stats["counters"].get("separation_near", 0) > 50
    # the cap was followed while closing: the commanded wheel speed never exceeds the cap the gap allows
    # (head-on, standing person: v = 2D / (T_r + sqrt(T_r^2 + 2D/a)), D = gap - margin); the measured
    # speed lags it by the plant's actuator lag (0.1 s), which the reaction time covers
    t_r, a = sep.reaction_time_s, sep.decel_mps2
    d = np.maximum(gap - sep.margin_m, 0.0)
    allowed = 2 * d / (t_r + np.sqrt(t_r**2 + 2 * d / a))
    commanded = np.array([float(np.max(np.abs(s.commanded[:2]))) for s in states])
    assert np.all(commanded <= allowed + 0.02), float(np.max(commanded - allowed))
    assert np.all(speed <= allowed + 0.1 * 1.0 + 0.02), float(np.max(speed - allowed))  # lag tau * rate + noise


def test_tracks_lost_speed_falls_to_creep_then_zero(router_port, tmp_path):
    states, site, stats = _run(router_port, tmp_path, person_x=1e6, tracks_for_s=3.0, seconds=6.5)
    sep = site.bridge.separation
    stamps = np.array([s.stamp_ns for s in states]) * 1e-9
    speed = np.array([float(np.max(np.abs(s.commanded[:2]))) for s in states])
    t_lost = stamps[0] + 3.0  # the publisher's tracks_for (its clock starts a few ms after ours)
    stale = (stamps > t_lost + sep.stale_after_s + 0.45) & (stamps < t_lost + sep.dead_after_s - 0.1)
    print(f"\ntracks lost: commanded {speed[stamps < t_lost].max():.2f} m/s before, {speed[stale].max():.3f} "
          f"m/s while stale, {speed[-1]:.3f} m/s at the end; counters {stats['counters']}")
    assert speed[stamps < t_lost].max() > SPEED - 0.05
    assert stale.any() and np.all(speed[stale] <= sep.creep_mps + 1e-9)
    dead = stamps > t_lost + sep.dead_after_s + 0.35  # + ramp from creep at the rate limit + schedule slack
    assert dead.any() and np.all(speed[dead] == 0.0)
    assert stats["counters"].get("separation_stale", 0) > 0 and stats["counters"].get("separation_dead", 0) > 0
