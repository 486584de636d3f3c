"""Issue 13's probes replayed on a running demo (real processes over Zenoh on
loopback) by a second Zenoh session that speaks for nobody:

- forged PlanCommands claiming `source = "cl"` with a huge `seq` and 0.7 m/s,
  unsigned and signed with a key that is not the central layer's, and a real
  signed command captured off the bus and replayed later;
- NodeDetections of a real node stamped +600 s, +5 s, +2 s and at epoch zero,
  from a ghost node the site does not have, with people at 1e9 m, and one on
  isn1's key claiming to be isn2's;
- a forged RobotState "at the goal"; forged Tracks (nobody near the bed) for
  the bridge's separation monitor;
- 2,000 malformed payloads on the detection, state and command keys.

The demo must complete with 0 collisions, every probe must be counted under
its reason in the Health messages of the bridge, the central layer and the
world, and the bed's applied input must never exceed what the real
(signed) plans commanded.
"""

from __future__ import annotations

import random
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from central_layer.planning.metrics import run_metrics
from schemas import keys
from schemas.bus import zenoh_config
from schemas.codec import encode
from schemas.messages import Header, PlanCommand, RobotState, Tracks
from schemas.signing import Signer, Verifier, generate_keypair
from sapcope.system import LocalSystem
from tests.conftest import REPO
from tests.test_cl_node import _detections

pytestmark = pytest.mark.integration
SITE = REPO / "deploy" / "site.toml"
NS = 1_000_000_000
N_MALFORMED = 2000


def _wait_moving(system: LocalSystem, speed: float, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        system.poll()
        with system.rec.lock:
            states = list(system.rec.states[-5:])
        if states and all(float(np.max(np.abs(s.commanded[:2]))) >= speed for _, s in states):
            return
        time.sleep(0.05)
    raise AssertionError(f"the bed never reached {speed} m/s within {timeout} s (logs: {system.launcher.log_dir})")


def _forged_command(robot: str, seq: int) -> bytes:
    now = time.time_ns()
    cmd = PlanCommand(header=Header(capture_ns=now), robot_id=robot, u0=np.array([0.7, 0.7, 0.0, 0.0]),
                      u_seq=np.tile([0.7, 0.7, 0.0, 0.0], (10, 1)), x_pred=np.zeros((11, 3)), plan_ns=now,
                      valid_until_ns=now + 10 * NS)
    return encode(cmd, source="cl", seq=seq, send_ns=now)


def _forged_state(robot: str, pose) -> bytes:
    now = time.time_ns()
    state = RobotState(header=Header(capture_ns=now), robot_id=robot, stamp_ns=now, pose=np.asarray(pose, float),
                       velocity=np.zeros(3), wheel_speed=np.zeros(2), steering=np.zeros(2), commanded=np.zeros(4),
                       mode="running")
    return encode(state, source=robot, seq=2**40, send_ns=now)


def _detections_payload(node: str, stamp_s: float, xy) -> bytes:
    return encode(_detections(node, stamp_s, xy), source=node, seq=2**40, send_ns=time.time_ns())


def test_probes_on_a_running_demo(tmp_path: Path) -> None:
    with LocalSystem(SITE, scenario="2p", run_dir=tmp_path) as system:
        site, robot = system.site, system.site.bridge.robot_id
        system.start()
        # the observer records the real plans: only what the central layer signed
        real_u0: list[np.ndarray] = []
        verifier = Verifier.from_file(tmp_path / "keys" / "command_verify.pem")
        system.bus.subscriber(keys.command(site.site, robot), PlanCommand, verifier=verifier,
                              callback=lambda c: real_u0.append(np.asarray(c.u0, float)))
        _wait_moving(system, 0.15, timeout=60)

        stranger = Signer.from_file(generate_keypair(tmp_path / "stranger")[0])
        conf = zenoh_config(site.zenoh.model_copy(update={"connect": (system.router_endpoint,), "mode": "client"}))
        rng = random.Random(13)
        sent = {"forged_unsigned": 0, "forged_stranger": 0}
        with zenoh.open(conf) as probe:
            cmd_key, state_key = keys.command(site.site, robot), keys.robot_state(site.site, robot)
            captured: list[tuple[bytes, bytes]] = []
            grab = probe.declare_subscriber(cmd_key, lambda s: captured.append(
                (s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else b"")))
            qos = dict(congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            cmd_pub = probe.declare_publisher(cmd_key, express=True, **qos)
            state_pub = probe.declare_publisher(state_key, **qos)
            det_pubs = {n: probe.declare_publisher(keys.detections(site.site, n), **qos)
                        for n in ("isn1", "isn2", "ghost")}
            time.sleep(1.0)
            grab.undeclare()
            assert captured, "no real command seen on the bus"

            # 1. forged commands: "cl", huge seq, full speed, valid for 10 s; unsigned and stranger-signed
            for i in range(40):
                payload = _forged_command(robot, 2**62 + i)
                cmd_pub.put(payload)
                sent["forged_unsigned"] += 1
                cmd_pub.put(payload, attachment=stranger.sign(cmd_key, payload))
                sent["forged_stranger"] += 1
                time.sleep(0.02)
                if i % 10 == 0:
                    system.poll()
            # a real signed command, replayed 1 s after it was sent
            for payload, attachment in captured[-5:]:
                cmd_pub.put(payload, attachment=attachment)

            # 2. detections of a real node stamped in the future and at epoch zero; a ghost; people at 1e9 m
            now_s = time.time()
            for dt in (600.0, 5.0, 2.0):
                det_pubs["isn1"].put(_detections_payload("isn1", now_s + dt, [6.0, 0.5]))
            det_pubs["isn1"].put(_detections_payload("isn1", 0.0, [6.0, 0.5]))
            det_pubs["ghost"].put(_detections_payload("ghost", time.time(), [6.0, 0.5]))
            det_pubs["isn2"].put(_detections_payload("isn2", time.time(), [1e9, 1e9]))
            det_pubs["isn1"].put(_detections_payload("isn2", time.time(), [6.0, 0.5]))  # isn1 posing as isn2

            # forged Tracks (nobody near the bed) for the bridge's separation monitor
            tracks_pub = probe.declare_publisher(keys.tracks(site.site), **qos)
            empty = Tracks(header=Header(capture_ns=time.time_ns()), stamp_ns=time.time_ns(),
                           track_id=np.zeros(0, np.int64), track_class=np.zeros(0, np.uint8), state=np.zeros((0, 5)),
                           cov=np.zeros((0, 5, 5)), confirmed=np.zeros(0, bool), last_update_ns=np.zeros(0, np.int64))
            for i in range(20):
                tracks_pub.put(encode(empty, source="cl", seq=2**40 + i, send_ns=time.time_ns()))

            # 3. a forged robot state "at the goal"
            goal = np.asarray(site.central.route[-1], float)
            for _ in range(3):
                state_pub.put(_forged_state(robot, [goal[0], goal[1], np.pi / 2]))
                time.sleep(0.05)

            # 4. malformed payloads on every key the processes listen to
            targets = [cmd_pub, state_pub, det_pubs["isn1"], det_pubs["isn2"]]
            for i in range(N_MALFORMED):
                targets[i % len(targets)].put(bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 96))))
                if i % 200 == 0:
                    system.poll()
                    time.sleep(0.01)
            probes_end = time.monotonic()

        # the run goes on to the goal
        deadline = time.monotonic() + 150
        while not system.world_done() and time.monotonic() < deadline:
            system.poll()
            time.sleep(0.05)
        assert system.world_done(), f"the demo did not complete (logs: {system.launcher.log_dir})"
        time.sleep(1.5)  # the last Health messages (the world exits once done: no launcher check here)

        world = system.health("sim")
        bridge, central = system.health("bridge"), system.health("central")
        for name, h in (("sim", world), ("bridge", bridge), ("central", central)):
            print(f"{name} rejected: {dict(h.rejected)}")
        print("central counters:", dict(central.counters))
        assert world.detail["goal_reached"] == "true"

        # 0 collisions, and the world's bed never jumped (the forged goal state was not believed)
        t, robot_xy, humans = system.rec.arrays(system.rec.world_start_s())
        run = run_metrics(t, robot_xy, humans, site.robot.length_m, site.robot.width_m, site.robot.human_radius_m,
                          reached=True)
        print(f"collisions {run.collisions}, clearance {run.clearance_m:.2f} m, time {run.time_s:.1f} s")
        assert run.collisions == 0
        steps = np.hypot(*np.diff(robot_xy[:, :2], axis=0).T)
        assert steps.max() < 0.3, f"the world's bed jumped {steps.max():.2f} m"
        assert np.hypot(*(robot_xy[-1, :2] - goal)) <= 2 * site.mpc.goal_tolerance_m + 1e-9

        # every probe counted under its reason
        assert bridge.rejected.get("unsigned", 0) >= sent["forged_unsigned"] + N_MALFORMED // 4 + 20  # + tracks
        assert bridge.rejected.get("bad_signature", 0) >= sent["forged_stranger"]
        replay = sum(bridge.rejected.get(k, 0) for k in ("stale", "expired", "duplicate_seq", "replayed"))
        assert replay >= 5, bridge.rejected
        assert central.rejected.get("detections/future_stamp", 0) >= 3
        assert central.rejected.get("detections/too_old", 0) >= 1
        assert central.rejected.get("detections/unknown_node", 0) >= 1
        assert central.rejected.get("detections/outside_map", 0) >= 1
        assert central.rejected.get("key_mismatch", 0) >= 1
        assert central.rejected.get("robot_state/robot_jump", 0) >= 1
        assert world.rejected.get("robot_state/robot_jump", 0) >= 1
        bus_reasons = {k: v for k, v in central.rejected.items() if "/" not in k}
        assert sum(bus_reasons.values()) >= 3 * N_MALFORMED // 4, central.rejected  # on detections x2 + state
        assert sum(v for k, v in world.rejected.items() if "/" not in k) >= N_MALFORMED // 4, world.rejected
        assert central.counters.get("tick_errors", 0) == 0

        # the bed never went faster than the real plans commanded
        with system.rec.lock:
            applied = np.array([np.abs(s.commanded[:2]).max() for _, s in system.rec.states])
            after = [s for t_rx, s in system.rec.states if t_rx > probes_end + 1.0]
        commanded = max(float(np.abs(u[:2]).max()) for u in real_u0)
        print(f"bed applied input max {applied.max():.3f} m/s, real plans max {commanded:.3f} m/s, "
              f"{len(real_u0)} real plans")
        assert applied.max() <= commanded + 1e-9
        assert after and max(s.last_cmd_seq for s in after) < 2**61, "a forged seq was obeyed"
