"""`sapcope central --site FILE`: the central-layer process.

One Zenoh session (`schemas.bus.Bus`, process "central", source "cl"):

- subscribes every node's `NodeDetections` (`sapcope/<site>/isn/*/detections`)
  and the robot's `RobotState`;
- publishes `Tracks` at `[central] publish_rate_hz` (>= 10 Hz), extrapolated
  to the publish time (`central_layer.perception_node.PerceptionLoop`);
- runs the planner (`central_layer.planning.planner.Planner.step`) at
  `[central] planner_rate_hz` once a fresh robot state has been received, from
  the people extrapolated to the plan time and the bed's pose rolled forward
  to it (`central_layer.delay_compensation`), and publishes `PlanCommand`
  (header.capture_ns = capture stamp of the oldest perception data the plan
  used), signed with `central.command_key` when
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

from central_layer.coverage import CoverageGuard, CoverageMap
from central_layer.delay_compensation import robot_pose_at
from central_layer.perception_node import PerceptionLoop, person_position_std
from central_layer.planning.planner import Planner
from central_layer.tracker import TrackSet
from central_layer.warmup import warm_central
from schemas import keys
from schemas.bus import Bus, HealthReporter
from schemas.messages import Header, NodeDetections, PlanCommand, RobotState, Tracks
from schemas.shell.sd_notify import notifier
from schemas.shell.signals import stop_event
from schemas.shell.site_args import add_site_arguments, site_from_args
from schemas.shell.startup import freeze_startup_objects
from schemas.signing import KeyFileError, Signer

log = logging.getLogger("sapcope.central")
NS = 1_000_000_000
# Period of the Health message (s).
HEALTH_PERIOD_S = 1.0
# Longest wait between loop iterations (s): frames are acted on within this.
MAX_WAIT_S = 0.005


def _planner(site):
    p = Planner(site.robot, site.mpc, site.ps_field, site.baselines, site.hallway, method=site.central.planner_method,
                safety=site.safety)
    p.set_route(np.asarray(site.central.route, dtype=float))
    return p


def _planner_or_none(site) -> Planner | None:
    """The planner, or None (logged) when it cannot be built: perception keeps running without it."""
    try:
        return _planner(site)
    except Exception as exc:  # the planner is another team's core: perception keeps running without it
        log.error("planner unavailable (%s): publishing tracks only", exc)
        return None


def run(site, *, mode: str | None = None, duration_s: float | None = None, stop: threading.Event | None = None,
        plan: bool = True) -> int:
    """The process loop (see module docstring). Returns the exit code."""
    stop = stop or threading.Event()
    signer = None
    if site.central.command_key is not None:
        signer = Signer.from_file(site.central.command_key)  # KeyFileError (a ValueError): one line in main()
    # every compiled kernel loaded (or compiled) before the first frame, and before we are alive, with the
    # site's tracker and planner settings; a planner the site cannot build is reported by _planner_or_none
    try:
        warm_central(site)
    except Exception as exc:
        log.warning("warm-up with the site's settings failed (%s): warming with the defaults", exc)
        warm_central()
    freeze_startup_objects()
    loop = PerceptionLoop(site, mode)
    planner = _planner_or_none(site) if plan else None
    t_end = None if duration_s is None else time.time_ns() + int(duration_s * NS)
    sd = notifier()
    with Bus(site.zenoh, site=site.site, process="central", source="cl", stop=stop) as bus:
        cycle = _Cycle(site, loop, planner, bus, signer)
        errors = 0
        log.info("central layer up: mode %s, tracks %.0f Hz, planner %s", loop.mode, site.central.publish_rate_hz,
                 "on" if planner else "off")
        sd.ready("central layer up")
        while not stop.is_set():
            now = time.time_ns()
            if t_end is not None and now >= t_end:
                break
            try:
                cycle.iterate(now)
            except Exception:  # degrade, never die: one bad iteration is logged and counted
                errors += 1
                loop.counters["tick_errors"] = errors
                log.exception("central loop iteration failed (%d so far)", errors)
            sd.tick()  # systemd's watchdog: this loop is alive
            wait_ns = cycle.next_pub - time.time_ns()
            stop.wait(min(max(wait_ns / NS, 0.0), MAX_WAIT_S))  # frames are acted on promptly
    return 0


class _Cycle:
    """One loop iteration of the process (module docstring) and what it keeps between iterations:
    the bus endpoints, when tracks are published next, when the last plan was made, the latest
    believed robot state and the coverage counters. Times are CL-clock int ns."""

    def __init__(self, site, loop: PerceptionLoop, planner: Planner | None, bus: Bus, signer: Signer | None) -> None:
        self.site, self.loop, self.planner = site, loop, planner
        central = site.central
        robot_id = central.robot_id
        self.det_sub = bus.subscriber(keys.all_detections(site.site), NodeDetections, key_check=keys.detections_match)
        self.state_sub = bus.subscriber(keys.robot_state(site.site, robot_id), RobotState, key_check=keys.robot_match)
        self.tracks_pub = bus.publisher(keys.tracks(site.site), Tracks, signer=signer)  # the bridge's monitor checks it
        self.cmd_pub = bus.publisher(keys.command(site.site, robot_id), PlanCommand, signer=signer)
        bus.watch_alive(on_change=loop.on_alive)
        self.health = HealthReporter(bus, period_s=HEALTH_PERIOD_S)
        self.pub_period = int(NS / central.publish_rate_hz)
        self.plan_period = int(NS / central.planner_rate_hz)
        # a plan comes at the earliest half a planner period after the last one (when fresh frames are
        # in), at the latest 1.5 periods after it
        self.plan_earliest, self.plan_latest = self.plan_period // 2, self.plan_period * 3 // 2
        self.guard = _coverage_guard(site)
        self.wheel_rate = float(min(site.robot.rate_bounds_per_second(site.mpc.t_s)[:2]))
        self.cov_counters = {"coverage_creep_plans": 0, "coverage_creep_ms": 0}
        self.cov_detail = {"coverage_path": "covered" if self.guard else "off"}
        self.next_pub = time.time_ns()
        self.last_plan_ns = 0
        self.state: RobotState | None = None
        self.state_rx_ns = 0
        self.last_ts: TrackSet | None = None

    def iterate(self, now: int) -> None:
        """Receive, publish tracks when due, plan when due, report health."""
        self._receive(now)
        if now >= self.next_pub:
            self._publish_tracks(now)
        self._maybe_plan(now)
        loop = self.loop
        cov = loop.coverage(now / NS)
        status = "ok" if all(v == "ok" for v in cov.values()) else "degraded"
        self.health.tick(status=status, counters={**loop.health_counters(), **self.cov_counters},
                         detail={**loop.health_detail(now / NS), **self.cov_detail}, rejected=dict(loop.rejected))

    def _receive(self, now: int) -> None:
        for msg in self.det_sub.drain():
            self.loop.on_detections(msg, time.time_ns() / NS)
        for latest in self.state_sub.drain():  # each one screened: a forged state among them is not believed
            if self.loop.on_robot_state(latest, now / NS):
                self.state, self.state_rx_ns = latest, now

    def _publish_tracks(self, now: int) -> None:
        """Tracks extrapolated to `now`, stamped with the capture time of the oldest data they rest on."""
        loop = self.loop
        self.next_pub = max(self.next_pub + self.pub_period, now)
        ts = loop.tick(now / NS)
        self.last_ts = ts
        fields = loop.tracks_fields(ts)
        oldest = loop.oldest_capture(now / NS)
        if oldest is None:  # no node sending: the tracks rest on the last data ever received (0: none)
            oldest = loop.newest_capture()
        cap = int(oldest * NS) if oldest is not None else 0
        self.tracks_pub.put(Tracks(header=Header(capture_ns=max(0, cap)), **fields))

    def _maybe_plan(self, now: int) -> None:
        """Plan as soon as every sending node has delivered a frame newer than the last plan (the
        nodes capture on a common time grid, so this is once per camera period, right after the
        frames land), and at the latest 1.5 periods after the last plan; only with a fresh robot
        state and a node sending (blind: no plan, so the bridge's watchdog stops the bed)."""
        loop = self.loop
        since_plan = now - self.last_plan_ns
        fresh_frames = since_plan >= self.plan_earliest and loop.all_sending_since(self.last_plan_ns / NS, now / NS)
        if self.planner is None or not (fresh_frames or since_plan >= self.plan_latest):
            return
        self.last_plan_ns = now
        fresh = self.state is not None and (now - self.state_rx_ns) <= self.site.central.robot_state_timeout_s * NS
        seeing = loop.oldest_capture(now / NS) is not None
        if fresh and self.last_ts is not None and seeing:
            self._plan(now, since_plan)

    def _plan(self, now: int, since_plan: int) -> None:
        """One planner step from the people and the bed's pose extrapolated to `now`; the command published."""
        loop, state, central = self.loop, self.state, self.site.central
        loop.tick(now / NS)  # apply the frames that just arrived
        ts_now = loop.cl.tracks_at(now / NS)  # extrapolated to the plan time
        humans = loop.humans(ts_now)
        oldest = loop.oldest_capture(now / NS)
        u = np.asarray(state.commanded, float)
        pose = robot_pose_at(state, now, self.site.robot)  # the bed's own state rolled forward to the plan time
        res = self.planner.step(now / NS, pose, u, humans, person_position_std(ts_now))
        u0 = self._coverage_cap(now, pose, res, u, since_plan)
        cap = int(oldest * NS) if oldest is not None else int(state.stamp_ns)
        self.cmd_pub.put(PlanCommand(
            header=Header(capture_ns=max(0, cap)), robot_id=central.robot_id,
            u0=u0, u_seq=np.asarray(res.u_seq, float),
            x_pred=np.asarray(res.x_pred, float), plan_ns=now,
            valid_until_ns=now + int(central.command_valid_s * NS), status=str(res.status),
            solve_ms=max(0.0, float(res.solve_ms)),
        ))

    def _coverage_cap(self, now: int, pose: np.ndarray, res, u: np.ndarray, since_plan: int) -> np.ndarray:
        """The plan's first input u0 (4,), capped to creep speed where the path over the braking
        distance runs through space no live node sees (coverage is part of safety)."""
        u0 = np.asarray(res.u0, float)
        guard = self.guard
        if guard is None:
            return u0
        verdict = guard.check(pose, res.x_pred, max(np.abs(u0[:2]).max(), np.abs(u[:2]).max()),
                              self.loop.live_nodes(now / NS))
        self.cov_detail["coverage_path"] = "covered" if verdict.covered else "uncovered"
        if not verdict.covered:
            u0 = guard.cap(u0, u, self.plan_period / NS, self.wheel_rate)
            self.cov_counters["coverage_creep_plans"] += 1
            self.cov_counters["coverage_creep_ms"] += int(min(since_plan, self.plan_latest) / 1e6)
        return u0


def _coverage_guard(site) -> CoverageGuard | None:
    """The coverage guard of `[central.coverage]`, or None when it is switched off."""
    cfg = site.central.coverage
    if not cfg.enabled:
        return None
    return CoverageGuard(CoverageMap.from_site(site), cfg, site.robot.length_m, site.robot.width_m)


def main(argv: list[str] | None = None) -> int:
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
    try:
        return run(site, mode=a.mode, duration_s=a.duration, stop=stop_event(), plan=not a.no_plan)
    except KeyFileError as exc:
        print(f"sapcope central: central.command_key: {exc}", file=sys.stderr)
        return 2
