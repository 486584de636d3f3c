"""The bridge and the world as real processes over Zenoh on loopback.

A fake central layer (its own process, bus source "cl") commands the bed;
an intruder publishes well-formed commands under another source and raw
garbage on the command key; then the fake central layer is SIGKILLed and the
time until the bridge's commanded wheel speed is 0 is measured against
watchdog timeout + ramp time; a restarted central layer (seq from 1) is
obeyed again; SIGTERM stops the bridge cleanly.
"""

from __future__ import annotations

import json
import signal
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

FAKE_CL = textwrap.dedent(
    """
    import sys, time, numpy as np
    from schemas.config.site import load_site
    from schemas.bus import Bus
    from schemas import keys
    from schemas.messages import Header, PlanCommand, Tracks
    site = load_site(sys.argv[1], [f'zenoh.connect=["tcp/127.0.0.1:{sys.argv[2]}"]'])
    speed = float(sys.argv[3])
    with Bus(site.zenoh, site=site.site, process="central", source=sys.argv[4]) as bus:
        pub = bus.publisher(keys.command(site.site, "bed1"), PlanCommand)
        tracks = bus.publisher(keys.tracks(site.site), Tracks)  # nobody around (the separation monitor's input)
        print("fake cl publishing", flush=True)
        while True:
            now = time.time_ns()
            tracks.put(Tracks(header=Header(capture_ns=now), stamp_ns=now, track_id=np.zeros(0, np.int64),
                              track_class=np.zeros(0, np.uint8), state=np.zeros((0, 5)), cov=np.zeros((0, 5, 5)),
                              confirmed=np.zeros(0, bool), last_update_ns=np.zeros(0, np.int64)))
            pub.put(PlanCommand(header=Header(capture_ns=now - 40_000_000), robot_id="bed1",
                                u0=np.array([speed, speed, 0.0, 0.0]), u_seq=np.zeros((10, 4)),
                                x_pred=np.zeros((21, 3)), plan_ns=now, valid_until_ns=now + 500_000_000))
            time.sleep(0.1)
    """
)


def router_argv(port: int) -> list[str]:
    return cli("router", "--listen", f"tcp/127.0.0.1:{port}")


@pytest.fixture(scope="module")
def router_port(tmp_path_factory):
    port = free_port()
    with Launcher(tmp_path_factory.mktemp("router-logs"), grace_s=3) as launcher:
        launcher.start(ProcessSpec("router", router_argv(port), ready_port=port, cwd=ROOT))
        launcher.wait_ready(timeout=30)
        yield port


def connect(port: int) -> str:
    return f'zenoh.connect=["tcp/127.0.0.1:{port}"]'


class Watcher:
    """Test-side bus: RobotState, WorldTruth and the world's Health with receive times."""

    def __init__(self, port: int) -> None:
        from schemas import keys
        from schemas.bus import Bus
        from schemas.config.site import load_site
        from schemas.messages import Health, RobotState, WorldTruth

        self.site = load_site(SITE, [connect(port)])
        self.states: list[tuple[float, object]] = []
        self.truths: list[tuple[float, object]] = []
        self.bus = Bus(self.site.zenoh, site=self.site.site, process="test", source="watcher").open()
        self.bus.subscriber(keys.robot_state(self.site.site, "bed1"), RobotState,
                            callback=lambda m: self.states.append((time.monotonic(), m)))
        self.bus.subscriber(keys.truth(self.site.site), WorldTruth,
                            callback=lambda m: self.truths.append((time.monotonic(), m)))
        self.world_health: list = []
        self.bus.subscriber(keys.health(self.site.site, "sim", "world"), Health,
                            callback=self.world_health.append)

    def wait(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(0.02)
        return False

    def latest(self):
        return self.states[-1][1] if self.states else None

    def close(self) -> None:
        self.bus.close()


def test_bridge_obeys_only_cl_stops_on_cl_loss_and_resumes(router_port, tmp_path):
    import zenoh

    from schemas import keys

    stats = tmp_path / "bridge_stats.json"
    watcher = Watcher(router_port)
    cfg = watcher.site.bridge
    try:
        with Launcher(tmp_path / "logs", grace_s=5) as launcher:
            launcher.start(ProcessSpec("bridge", [*cli("bridge"), "--site", SITE, "--set", connect(router_port),
                                                  "--stats-json", stats], ready_log="bridge running", cwd=ROOT))
            launcher.wait_ready(timeout=60)
            assert watcher.wait(lambda: watcher.latest() is not None, 10), "no RobotState from the bridge"
            assert watcher.latest().mode == "idle"

            # the central layer and an intruder command the bed at the same time
            launcher.start(ProcessSpec("cl", [PY, "-c", FAKE_CL, SITE, router_port, SPEED, "cl"],
                                       ready_log="fake cl publishing", cwd=ROOT))
            launcher.start(ProcessSpec("intruder", [PY, "-c", FAKE_CL, SITE, router_port, 0.7, "intruder"],
                                       ready_log="fake cl publishing", cwd=ROOT))
            launcher.wait_ready(["cl", "intruder"], timeout=60)
            raw = zenoh.open(_raw_config(router_port))
            try:  # flood the command key with garbage, wrong versions/schemas and oversized payloads
                for payload in malformed_payloads():  # BLOCK: none of them may be dropped on the way
                    raw.put(keys.command(watcher.site.site, "bed1"), payload,
                            congestion_control=zenoh.CongestionControl.BLOCK)
            finally:
                raw.close()
            assert watcher.wait(lambda: watcher.latest().wheel_speed[0] > SPEED - 0.05, 10)
            t_run = time.monotonic()
            time.sleep(1.0)
            window = [m for t, m in watcher.states if t >= t_run]
            assert all(m.mode == "running" for m in window)
            assert max(m.commanded[0] for m in window) <= SPEED + 1e-9, "an intruder's command was applied"
            rate = (len(window) - 1) / ((window[-1].stamp_ns - window[0].stamp_ns) * 1e-9)
            assert 16 <= rate <= 24, f"RobotState at {rate:.1f} Hz"
            assert all(m.last_cmd_capture_ns > 0 for m in window)

            # kill the central layer: commanded speed must reach 0 within watchdog + ramp
            launcher.kill("intruder")
            moving = watcher.latest().commanded.copy()
            bound = cfg.watchdog_timeout_s + float(np.max(np.abs(moving[:2]))) / cfg.stop_decel_mps2
            t_kill, t_kill_ns = time.monotonic(), time.time_ns()
            launcher.kill("cl")
            assert watcher.wait(lambda: watcher.latest().commanded[0] == 0.0, bound + 3)
            # measured on the bridge's own stamps (same host clock), not on delivery to this test
            zero_ns = next(m.stamp_ns for _, m in watcher.states
                           if m.stamp_ns > t_kill_ns and m.commanded[0] == 0.0 and m.commanded[1] == 0.0)
            elapsed = (zero_ns - t_kill_ns) * 1e-9
            print(f"\ncentral layer killed: commanded speed 0 after {elapsed:.3f} s "
                  f"(watchdog {cfg.watchdog_timeout_s} s + ramp {bound - cfg.watchdog_timeout_s:.2f} s = {bound:.2f} s)")
            # the last command was sent up to 0.1 s before the kill; the state is sampled at 20 Hz
            assert elapsed <= bound + 0.1
            stop_states = [m for t, m in watcher.states if t > t_kill]
            assert any(m.mode == "stopping" for m in stop_states)
            assert "watchdog_timeout" in watcher.latest().faults or "command_expired" in watcher.latest().faults

            # restart: a new central layer (seq starts again at 1) is obeyed without operator action
            launcher.start(ProcessSpec("cl", [PY, "-c", FAKE_CL, SITE, router_port, 0.3, "cl"],
                                       ready_log="fake cl publishing", cwd=ROOT))
            assert watcher.wait(lambda: watcher.latest().mode == "running" and watcher.latest().commanded[0] > 0.1, 30)

            # operator e-stop (SIGUSR1) overrides the running central layer; SIGUSR2 releases it
            bridge = launcher.procs["bridge"].popen
            bridge.send_signal(signal.SIGUSR1)
            assert watcher.wait(lambda: watcher.latest().mode == "estop" and watcher.latest().commanded[0] == 0.0, 5)
            bridge.send_signal(signal.SIGUSR2)
            assert watcher.wait(lambda: watcher.latest().mode == "running", 5)
            launcher.kill("cl")

            assert launcher.stop("bridge") == 0  # SIGTERM: controlled stop, exit 0
        result = json.loads(stats.read_text())
        print("bridge stats:", result)
        assert result["rejected"].get("unauthorised_source", 0) >= 5
        rejected = result["rejected"]
        assert rejected.get("malformed:malformed", 0) == 150
        assert rejected.get("malformed:wrong_version", 0) == 20
        assert rejected.get("malformed:wrong_schema", 0) == 20
        assert rejected.get("malformed:oversized", 0) == 2
        assert result["counters"]["accepted"] >= 10 and result["counters"].get("source_restarts", 0) == 1
        assert 0 < result["latency_ms_p50"] < 1000
    finally:
        watcher.close()


def malformed_payloads() -> list[bytes]:
    """150 garbage, 20 next-major-version commands (claiming source "cl"), 20 RobotStates, 2 oversized."""
    from schemas.codec import MAX_PAYLOAD_BYTES, encode
    from schemas.messages import PlanCommand, RobotState

    now = time.time_ns()
    cmd = PlanCommand(robot_id="bed1", u0=np.full(4, 0.7), u_seq=np.zeros((10, 4)), x_pred=np.zeros((21, 3)),
                      plan_ns=now, valid_until_ns=now + 10**10)
    state = RobotState(robot_id="bed1", stamp_ns=now, pose=np.zeros(3), velocity=np.zeros(3),
                       wheel_speed=np.zeros(2), steering=np.zeros(2), commanded=np.zeros(4),
                       last_cmd_seq=0, last_cmd_capture_ns=0)
    out = [b"\x93garbage" * (k % 7 + 1) for k in range(150)]
    next_major = f"{int(PlanCommand.VERSION.split('.')[0]) + 1}.0"
    out += [encode(cmd, source="cl", seq=10**6 + k, version=next_major) for k in range(20)]
    out += [encode(state, source="cl", seq=k) for k in range(20)]
    out += [b"\x00" * (MAX_PAYLOAD_BYTES + 1)] * 2
    return out


def _raw_config(port: int):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def test_world_publishes_truth_and_follows_the_robot_state(router_port, tmp_path):
    record = tmp_path / "run.npz"
    watcher = Watcher(router_port)
    try:
        with Launcher(tmp_path / "logs", grace_s=5) as launcher:
            launcher.start(ProcessSpec("bridge", [*cli("bridge"), "--site", SITE, "--set", connect(router_port)],
                                       ready_log="bridge running", cwd=ROOT))
            launcher.start(ProcessSpec("sim", [*cli("sim"), "--site", SITE, "--set", connect(router_port),
                                               "--scenario", "6p", "--no-wait", "--timeout", "4", "--record", record],
                                       ready_log="sim running", cwd=ROOT))
            launcher.wait_ready(timeout=60)
            code = launcher.wait("sim", timeout=30)
            assert code == 3  # timeout: nobody drove the bed to its goal
        assert len(watcher.truths) >= 30
        stamps = [t for t, _ in watcher.truths]
        rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        print(f"\nWorldTruth at {rate:.1f} Hz, people present at the end: {len(watcher.truths[-1][1].person_id)}")
        assert 20 <= rate <= 40
        last = watcher.truths[-1][1]
        assert last.done and last.joints.shape[1:] == (17, 3) and len(last.person_id) >= 1
        # the world's robot is the bridge's plant (the scenario's start pose), not a copy of the plan
        state = watcher.latest()
        assert np.allclose(last.robot_pose[:2], state.pose[:2], atol=0.05)
        run = np.load(record)
        assert run["humans"].shape[1:] == (6, 3) and run["robot"].shape[1] == 3 and not bool(run["completed"])
        assert run["u"].shape == (len(run["t"]), 4) and len(run["t"]) >= 60
        final = watcher.world_health[-1].detail
        assert final["outcome"] == "timeout" and final["goal_reached"] == "false" and int(final["started_ns"]) > 0
    finally:
        watcher.close()


def test_bridge_process_with_the_serial_driver(router_port, tmp_path):
    """`sapcope bridge` with driver=serial against the simulated board on a pty."""
    import os

    from sim.board_sim import open_board
    from schemas.config.planning import RobotConfig
    from sim.bed_plant import BedPlant

    board, path, master, slave = open_board(BedPlant(RobotConfig(), seed=0, pose=(1.5, 0.0, 0.0)))
    watcher = Watcher(router_port)
    try:
        with Launcher(tmp_path / "logs", grace_s=5) as launcher:
            launcher.start(ProcessSpec("bridge", [*cli("bridge"), "--site", SITE, "--set", connect(router_port),
                                                  "--set", "bridge.driver=serial", "--set", f"bridge.serial_port={path}"],
                                       ready_log="bridge running", cwd=ROOT))
            launcher.start(ProcessSpec("cl", [PY, "-c", FAKE_CL, SITE, router_port, 0.4, "cl"],
                                       ready_log="fake cl publishing", cwd=ROOT))
            launcher.wait_ready(timeout=60)
            assert watcher.wait(lambda: watcher.latest() is not None and watcher.latest().wheel_speed[0] > 0.35, 15)
            time.sleep(0.5)
            state = watcher.latest()
            assert state.mode == "running" and state.pose[0] > 1.6 and not state.faults
            assert board.setpoints > 20 and board.bad_frames == 0
            # SIGTERM while the central layer is still commanding: ramp to a standstill, then exit 0
            t_term = time.time_ns()
            assert launcher.stop("bridge") == 0
            final = watcher.latest()
            assert final.stamp_ns > t_term and final.commanded[0] == 0.0 and final.commanded[1] == 0.0
            assert final.mode in ("stopping", "idle")
    finally:
        watcher.close()
        board.stop_event.set()
        board.join(2)
        os.close(master)
        os.close(slave)
