"""`sapcope central --site FILE`: the central-layer process.

One Zenoh session (`schemas.bus.Bus`, process "central", source "cl"):

- subscribes every node's `NodeDetections` (`sapcope/<site>/isn/*/detections`)
  and the robot's `RobotState`;
- publishes `Tracks` at `[central] publish_rate_hz` (>= 10 Hz), extrapolated
  to the publish time (`central_layer.perception_node.PerceptionLoop`);
- runs the planner (`central_layer.planning.planner.Planner.step`) at
  `[central] planner_rate_hz` once a fresh robot state has been received and
  publishes `PlanCommand` (header.capture_ns = capture stamp of the oldest
  perception data the plan used), signed with `central.command_key` when
  set (Ed25519 in the Zenoh attachment, `schemas.signing`: the bridges obey
  only what the key holder signed);
- watches liveliness: nodes coming and going change coverage, never the
  process; where the plan's path over the braking distance runs through space
  no live node sees, the outgoing command is capped to creep speed
  (`central_layer.coverage`, `[central.coverage]`; counted in Health as
  `coverage_creep_plans` / `coverage_creep_ms`); an exception in one loop
  iteration is logged and counted, the loop goes on; SIGTERM / SIGINT stop it
  cleanly.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

import numpy as np

from schemas import kinematics
from schemas.messages import RobotState

log = logging.getLogger("sapcope.central")
NS = 1_000_000_000


def _planner(site):
    from central_layer.planning.planner import Planner

    p = Planner(site.robot, site.mpc, site.ps_field, site.baselines, site.hallway, method=site.central.planner_method,
                safety=site.safety)
    p.set_route(np.asarray(site.central.route, dtype=float))
    return p


def run(site, *, mode: str | None = None, duration_s: float | None = None, stop: threading.Event | None = None,
        plan: bool = True) -> int:
    """The process loop (see module docstring). Returns the exit code."""
    from central_layer.perception_node import PerceptionLoop
    from schemas import keys
    from schemas.bus import Bus, HealthReporter
    from schemas.messages import Header, NodeDetections, PlanCommand, RobotState, Tracks
    from central_layer.warmup import warm_central
    from schemas.shell.startup import freeze_startup_objects

    stop = stop or threading.Event()
    signer = None
    if site.central.command_key is not None:
        from schemas.signing import Signer

        signer = Signer.from_file(site.central.command_key)  # KeyFileError (a ValueError): one line in main()
    warm_central()  # every compiled kernel loaded (or compiled) before the first frame, and before we are alive
    freeze_startup_objects()
    loop = PerceptionLoop(site, mode)
    central = site.central
    robot_id = central.robot_id
    pub_period = int(NS / central.publish_rate_hz)
    plan_period = int(NS / central.planner_rate_hz)
    planner = None
    if plan:
        try:
            planner = _planner(site)
        except Exception as exc:  # the planner is another team's core: perception keeps running without it
            log.error("planner unavailable (%s): publishing tracks only", exc)
    guard = _coverage_guard(site)
    wheel_rate = float(min(site.robot.rate_bounds_per_second(site.mpc.t_s)[:2]))
    cov_counters = {"coverage_creep_plans": 0, "coverage_creep_ms": 0}
    cov_detail = {"coverage_path": "covered" if guard else "off"}
    t_end = None if duration_s is None else time.time_ns() + int(duration_s * NS)
    from schemas.shell.sd_notify import notifier

    sd = notifier()
    with Bus(site.zenoh, site=site.site, process="central", source="cl", stop=stop) as bus:
        det_sub = bus.subscriber(keys.all_detections(site.site), NodeDetections, key_check=keys.detections_match)
        state_sub = bus.subscriber(keys.robot_state(site.site, robot_id), RobotState, key_check=keys.robot_match)
        tracks_pub = bus.publisher(keys.tracks(site.site), Tracks, signer=signer)  # the bridge's monitor checks it
        cmd_pub = bus.publisher(keys.command(site.site, robot_id), PlanCommand, signer=signer)
        bus.watch_alive(on_change=loop.on_alive)
        health = HealthReporter(bus, period_s=1.0)
        next_pub = time.time_ns()
        last_plan_ns = 0
        state: RobotState | None = None
        state_rx_ns = 0
        last_ts = None
        errors = 0
        log.info("central layer up: mode %s, tracks %.0f Hz, planner %s", loop.mode, central.publish_rate_hz,
                 "on" if planner else "off")
        sd.ready("central layer up")
        while not stop.is_set():
            now = time.time_ns()
            if t_end is not None and now >= t_end:
                break
            try:
                for msg in det_sub.drain():
                    loop.on_detections(msg, time.time_ns() / NS)
                for latest in state_sub.drain():  # each one screened: a forged state among them is not believed
                    if loop.on_robot_state(latest, now / NS):
                        state, state_rx_ns = latest, now
                if now >= next_pub:
                    next_pub = max(next_pub + pub_period, now)
                    ts = loop.tick(now / NS)
                    last_ts = ts
                    fields = loop.tracks_fields(ts)
                    oldest = loop.oldest_capture(now / NS)
                    if oldest is None:  # no node sending: the tracks rest on the last data ever received (0: none)
                        oldest = loop.newest_capture()
                    cap = int(oldest * NS) if oldest is not None else 0
                    tracks_pub.put(Tracks(header=Header(capture_ns=max(0, cap)), **fields))
                # Plan as soon as every sending node has delivered a frame newer
                # than the last plan (the nodes capture on a common time grid,
                # so this is once per camera period, right after the frames
                # land), and at the latest 1.5 periods after the last plan.
                since_plan = now - last_plan_ns
                fresh_frames = since_plan >= plan_period // 2 and loop.all_sending_since(last_plan_ns / NS, now / NS)
                if planner is not None and (fresh_frames or since_plan >= plan_period * 3 // 2):
                    last_plan_ns = now
                    fresh = state is not None and (now - state_rx_ns) <= central.robot_state_timeout_s * NS
                    # No node sending = blind: no plan, so the bridge's watchdog stops the bed.
                    seeing = loop.oldest_capture(now / NS) is not None
                    if fresh and last_ts is not None and seeing:
                        loop.tick(now / NS)  # apply the frames that just arrived
                        ts_now = loop.cl.tracks_at(now / NS)  # extrapolated to the plan time
                        humans = loop.humans(ts_now)
                        oldest = loop.oldest_capture(now / NS)
                        u = np.asarray(state.commanded, float)
                        pose = robot_pose_at(state, now, site.robot)
                        res = planner.step(now / NS, pose, u, humans, person_position_std(ts_now))
                        u0 = np.asarray(res.u0, float)
                        if guard is not None:  # coverage is part of safety: creep where no live node sees the path
                            verdict = guard.check(pose, res.x_pred, max(np.abs(u0[:2]).max(), np.abs(u[:2]).max()),
                                                  loop.live_nodes(now / NS))
                            cov_detail["coverage_path"] = "covered" if verdict.covered else "uncovered"
                            if not verdict.covered:
                                u0 = guard.cap(u0, u, plan_period / NS, wheel_rate)
                                cov_counters["coverage_creep_plans"] += 1
                                cov_counters["coverage_creep_ms"] += int(min(since_plan, plan_period * 3 // 2) / 1e6)
                        cap = int(oldest * NS) if oldest is not None else int(state.stamp_ns)
                        cmd_pub.put(PlanCommand(
                            header=Header(capture_ns=max(0, cap)), robot_id=robot_id,
                            u0=u0, u_seq=np.asarray(res.u_seq, float),
                            x_pred=np.asarray(res.x_pred, float), plan_ns=now,
                            valid_until_ns=now + int(central.command_valid_s * NS), status=str(res.status),
                            solve_ms=max(0.0, float(res.solve_ms)),
                        ))
                cov = loop.coverage(now / NS)
                status = "ok" if all(v == "ok" for v in cov.values()) else "degraded"
                health.tick(status=status, counters={**loop.health_counters(), **cov_counters},
                            detail={**loop.health_detail(now / NS), **cov_detail}, rejected=dict(loop.rejected))
            except Exception:  # degrade, never die: one bad iteration is logged and counted
                errors += 1
                loop.counters["tick_errors"] = errors
                log.exception("central loop iteration failed (%d so far)", errors)
            sd.tick()  # systemd's watchdog: this loop is alive
            wait_ns = next_pub - time.time_ns()
            stop.wait(min(max(wait_ns / NS, 0.0), 0.005))  # at most 5 ms: frames are acted on promptly
    return 0


def _coverage_guard(site):
    """The coverage guard of `[central.coverage]`, or None when it is switched off."""
    from central_layer.coverage import CoverageGuard, CoverageMap

    cfg = site.central.coverage
    if not cfg.enabled:
        return None
    return CoverageGuard(CoverageMap.from_site(site), cfg, site.robot.length_m, site.robot.width_m)


def person_position_std(ts) -> np.ndarray:
    """Position standard deviation [m] of the planner's people (confirmed PERSON tracks, the rows of
    ``PerceptionLoop.humans``): sqrt of the larger of the track's x and y variances. ``(H,)``."""
    m = ts.confirmed & (ts.track_class == 0)
    cov = np.asarray(ts.cov, float)[m]
    return np.sqrt(np.maximum(np.maximum(cov[:, 0, 0], cov[:, 1, 1]), 0.0)) if len(cov) else np.zeros(0)


def robot_pose_at(state: RobotState, now_ns: int, robot) -> np.ndarray:
    """The bed's pose at ``now_ns``: its reported pose rolled forward over the
    report's age (at most 0.5 s) with the input it was commanded, in steps of
    at most 20 ms of the kinematic model (delay compensation of the robot's
    own state, as the tracker does for the people). ``(3,)``."""
    age_s = min(max((now_ns - state.stamp_ns) / NS, 0.0), 0.5)
    pose = np.array(state.pose, dtype=float)  # a writable copy: the message arrays are read-only (numba kernels)
    steps = int(np.ceil(age_s / 0.02))
    for _ in range(steps):
        pose = kinematics.step(pose, np.asarray(state.commanded, float), robot.l_f, robot.l_r, age_s / steps)
    return pose


def main(argv: list[str] | None = None) -> int:
    from schemas.shell.signals import stop_event
    from schemas.shell.site_args import add_site_arguments, site_from_args

    ap = argparse.ArgumentParser(prog="sapcope central", description=__doc__.split("\n\n")[0])
    add_site_arguments(ap)
    ap.add_argument("--mode", choices=("delay_aware", "baseline"), default=None, help="override [central] mode")
    ap.add_argument("--no-plan", action="store_true", help="perception only (no planner, no commands)")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds (tests)")
    a = ap.parse_args(argv)
    try:
        site = site_from_args(a)
    except (ValueError, OSError) as exc:
        print(f"sapcope central: {exc}", file=sys.stderr)
        return 2
    from schemas.signing import KeyFileError

    try:
        return run(site, mode=a.mode, duration_s=a.duration, stop=stop_event(), plan=not a.no_plan)
    except KeyFileError as exc:
        print(f"sapcope central: central.command_key: {exc}", file=sys.stderr)
        return 2
