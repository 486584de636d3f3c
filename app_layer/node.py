"""The bed bridge process: `sapcope bridge --site FILE --robot ID`.

A thin shell around the pure cores (command gate, limits, watchdog) and an
actuator driver:

    PlanCommand (reliable) --> gate --> controller (watchdog, modes, limits) --> driver
                                          ^ separation cap                         |
    Tracks (latest) --> separation monitor                                         |
    RobotState at state_rate_hz (20 Hz) <-----------------------------------------'
    Health every second (accepted / rejected counts, capture->command latency,
    separation interventions by reason)

- Commands are received in Zenoh's thread, stamped with their arrival time and
  queued; the control loop (bridge.control_rate_hz, 50 Hz) gates them, steps
  the controller and sends the setpoint to the driver.
- Origin: with `bridge.command_public_key` set, a command whose Ed25519
  signature (Zenoh attachment, `schemas.signing`) is missing or not the
  central layer's is dropped before it is decoded, counted as `unsigned` /
  `bad_signature`; `header.source` is only the payload's claim. Unset: a
  warning at start and Health detail `command_auth: none`.
- Malformed payloads are rejected by the typed subscriber (counted by reason),
  commands from sources not in `bridge.allowed_sources` count as
  `unauthorised_source` (dropped before the bounded inbox, so a flood of them
  cannot evict the central layer's commands), stale / expired / replayed ones
  by their reason (the full gate runs in the control loop).
- Latency: for every accepted command, arrival time minus the command's
  `header.capture_ns` (the capture stamp of the oldest perception data the
  plan used) -- "capture to command at the bridge". Percentiles go into the
  Health message and the `--stats-json` file written at exit.
- Speed-and-separation monitor (`app_layer.separation`, `[bridge.separation]`):
  the central layer's `Tracks` (only from `bridge.allowed_sources`; others
  count as `tracks_unauthorised_source`) and the driver's own pose/velocity
  give a wheel-speed cap each tick, applied to the followed command before the
  absolute/rate limits, so a falling cap is followed at the rate limit. Stale
  tracks cap to creep speed, none or dead tracks to zero. Cycles in which it
  lowered the speed are counted as `separation_<reason>` in Health.
- The watchdog runs on the monotonic clock; the wall clock is only used to
  compare the command's stamps (which are wall-clock ns from other hosts).
- SIGTERM / SIGINT: controlled stop (ramp to zero within the rate limits),
  a final RobotState, then exit 0. SIGUSR1 latches the e-stop, SIGUSR2 resets it.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app_layer.command_gate import MALFORMED, UNAUTHORISED, CommandGate
from app_layer.drivers import make_driver
from app_layer.drivers.base import Driver, DriverError, Feedback
from app_layer.separation import SeparationCap, SeparationMonitor
from app_layer.watchdog import BridgeController, Mode
from schemas import keys, kinematics
from schemas.bus import Bus
from schemas.errors import ConfigError
from schemas.messages import Header, Health, PlanCommand, RobotState, Tracks
from schemas.shell.exit_codes import EXIT_DEVICE
from schemas.shell.sd_notify import notifier
from schemas.shell.signals import stop_event
from schemas.shell.site_args import add_site_arguments, site_from_args
from schemas.signing import REASONS as ORIGIN_REASONS
from schemas.signing import KeyFileError, Verifier

log = logging.getLogger("sapcope.bridge")

LATENCY_WINDOW = 20000  # capture->command latencies kept for the percentiles (about 7 min at 50 Hz)
HEALTH_PERIOD_S = 1.0  # Health message period (s)
STOP_GRACE_S = 2.0  # a stop ramp that takes this much longer than planned ends anyway (s)

# (site, bridge section) -> the simulated driver; `sapcope bridge` plugs in sim.bed_driver.sim_driver
DriverFactory = Callable[[Any, Any], Driver]


class LimitsLooserThanRobot(ValueError):
    """The bridge's limits would let through inputs the robot config forbids."""


def check_limits_against_robot(bridge, robot, t_s: float) -> None:
    """Refuse bridge limits looser than the robot's (abs and per-second rate)."""
    robot_abs = (robot.v_max, robot.v_max, robot.steer_max, robot.steer_max)
    robot_rate = robot.rate_bounds_per_second(t_s)
    for name, mine, theirs in (("abs_limit", bridge.abs_limit, robot_abs), ("rate_limit", bridge.rate_limit, robot_rate)):
        for i, (a, b) in enumerate(zip(mine, theirs)):
            if a > b * (1 + 1e-9):
                raise LimitsLooserThanRobot(
                    f"bridge.{name}[{i}] = {a} is looser than the robot's {b}; "
                    f"lower bridge.{name} (the bridge may be tighter, never looser)"
                )


def percentile_ms(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else 0.0


class BridgeNode:
    """The bridge's shell: bus endpoints, control loop, counters."""

    def __init__(self, site, bridge, driver: Driver, *, stats_json: Path | None = None) -> None:
        self.site = site
        self.cfg = bridge
        self.robot_id = bridge.robot_id
        self.driver = driver
        self.gate = CommandGate.from_config(bridge)
        self.ctrl = BridgeController.from_config(bridge)
        self.stats_json = stats_json
        self.stop_event = threading.Event()
        self.counters: collections.Counter[str] = collections.Counter()
        self.gate_rejected: collections.Counter[str] = collections.Counter()
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self.last_cmd_seq = 0
        self.last_cmd_capture_ns = 0
        self.feedback = Feedback()
        self._inbox: collections.deque = collections.deque(maxlen=64)
        self._inbox_lock = threading.Lock()
        self._estop_request: bool | None = None
        self._shutting_down = False
        self.monitor = SeparationMonitor(bridge.separation, site.robot.length_m, site.robot.width_m)
        self.sep_cap = SeparationCap(0.0, "dead", float("inf"), 0.0)
        self._tracks = None  # latest Tracks from an allowed source (set in Zenoh's thread)
        self._bus = Bus(site.zenoh, site=site.site, process="bridge", source=self.robot_id)
        self._keys = keys
        self.verifier = None
        if bridge.command_public_key is not None:
            self.verifier = Verifier.from_file(bridge.command_public_key)  # KeyFileError: a one-line message

    # -- bus callbacks (Zenoh thread) ------------------------------------------------
    def _on_command(self, msg) -> None:
        recv_ns, recv_mono = time.time_ns(), time.monotonic()
        with self._inbox_lock:
            # unauthorised sources are dropped here, in Zenoh's thread, so a flood of
            # well-formed foreign commands can never push the central layer's out of the inbox
            if msg.header.source not in self.cfg.allowed_sources:
                self.gate_rejected[UNAUTHORISED] += 1
                return
            self._inbox.append((msg, recv_ns, recv_mono))

    def _on_tracks(self, msg) -> None:
        if msg.header.source not in self.cfg.allowed_sources:
            with self._inbox_lock:
                self.gate_rejected["tracks_unauthorised_source"] += 1
            return
        self._tracks = (msg, time.time_ns())  # latest wins; consumed by the control loop

    def _separation(self, now_ns: int) -> SeparationCap:
        """The monitor's cap now, from the latest Tracks and the driver's own pose/velocity."""
        latest, self._tracks = self._tracks, None
        if latest is not None:
            tracks, recv_ns = latest
            try:
                self.monitor.update_tracks(tracks.stamp_ns, tracks.state, tracks.track_class, tracks.confirmed,
                                           tracks.cov, received_ns=recv_ns, capture_ns=tracks.header.capture_ns)
            except ValueError as exc:  # shapes the codec let through but the monitor can not use
                self.counters["tracks_unusable"] += 1
                log.warning("unusable tracks: %s", exc)
        fb, target = self.feedback, self.ctrl.target
        pose = np.asarray(fb.pose, float)
        # direction the followed command drives the CG in (used while the bed stands)
        travel = None if target is None else kinematics.derivatives(pose, target, self.site.robot.l_f,
                                                                     self.site.robot.l_r)[:2]
        return self.monitor.cap(pose, np.asarray(fb.velocity, float), now_ns, travel_dir=travel)

    def request_estop(self, latch: bool) -> None:
        self._estop_request = latch

    # -- one control tick ------------------------------------------------------------
    def _gate_commands(self) -> None:
        with self._inbox_lock:
            batch = list(self._inbox)
            self._inbox.clear()
        for msg, recv_ns, recv_mono in batch:
            h = msg.header
            decision = self.gate.check(
                source=h.source,
                robot_id=msg.robot_id,
                seq=h.seq,
                plan_t=msg.plan_ns * 1e-9,
                valid_until_t=msg.valid_until_ns * 1e-9,
                now=recv_ns * 1e-9,
            )
            if not decision.accepted:
                with self._inbox_lock:
                    self.gate_rejected[decision.reason] += 1
                continue
            if self._shutting_down:  # SIGTERM: the stop ramp wins over live commands
                self.counters["ignored_shutting_down"] += 1
                continue
            if decision.restarted:
                self.counters["source_restarts"] += 1
                log.info("command source %s restarted (seq %d)", h.source, h.seq)
            # valid_until on the monotonic clock: mono_recv + (valid_until - wall_recv)
            valid_until_mono = recv_mono + (msg.valid_until_ns - recv_ns) * 1e-9
            if self.ctrl.command(np.asarray(msg.u0, dtype=float), valid_until_mono, recv_mono):
                self.counters["accepted"] += 1
                self.last_cmd_seq = h.seq
                self.last_cmd_capture_ns = h.capture_ns
                if h.capture_ns > 0:
                    self.latency_ms.append((recv_ns - h.capture_ns) * 1e-6)
            else:
                self.counters["ignored_in_estop"] += 1

    def tick(self, now_mono: float, dt: float) -> None:
        if self._estop_request is not None:
            if self._estop_request:
                self.ctrl.estop()
                self.driver.estop()
                log.warning("e-stop latched by operator")
            else:
                self.ctrl.reset_estop()
                self.driver.reset_estop()
                log.warning("e-stop reset by operator")
            self._estop_request = None
        self._gate_commands()
        cap = self.sep_cap = self._separation(time.time_ns())
        u = self.ctrl.step(now_mono, shape=lambda target: self.monitor.limit(target, cap))
        try:
            self.feedback = self.driver.apply(u, dt)
        except DriverError as exc:
            self.counters["driver_errors"] += 1
            self.feedback = Feedback(
                pose=self.feedback.pose, velocity=np.zeros(3), wheel_speed=np.zeros(2),
                steering=self.feedback.steering, faults=[f"driver_error: {exc}"],
            )
            if self.ctrl.mode is not Mode.ESTOP:
                self.ctrl.estop()
        if self.feedback.estop and self.ctrl.mode is not Mode.ESTOP:
            log.warning("actuator reports e-stop")
            self.ctrl.estop()

    # -- messages -------------------------------------------------------------------
    def robot_state(self, stamp_ns: int):
        fb = self.feedback
        faults = list(fb.faults)
        if self.ctrl.trip_reason:
            faults.append(self.ctrl.trip_reason)
        return RobotState(
            header=Header(capture_ns=stamp_ns),
            robot_id=self.robot_id,
            stamp_ns=stamp_ns,
            pose=np.asarray(fb.pose, float),
            velocity=np.asarray(fb.velocity, float),
            wheel_speed=np.asarray(fb.wheel_speed, float),
            steering=np.asarray(fb.steering, float),
            commanded=self.ctrl.u.copy(),
            mode=self.ctrl.mode.value,
            faults=faults,
            last_cmd_seq=self.last_cmd_seq,
            last_cmd_capture_ns=self.last_cmd_capture_ns,
        )

    def rejected(self) -> dict[str, int]:
        with self._inbox_lock:
            total = collections.Counter(self.gate_rejected)
        for reason, n in self._bus.rejected().items():
            total[reason if reason in ORIGIN_REASONS else f"{MALFORMED}:{reason}"] += n
        return dict(total)

    def stats(self) -> dict:
        lat = list(self.latency_ms)
        counters = dict(self.counters)
        counters.update({f"separation_{k}": int(v) for k, v in self.monitor.interventions.items()})
        return {
            "robot_id": self.robot_id,
            "mode": self.ctrl.mode.value,
            "counters": counters,
            "rejected": self.rejected(),
            "rejected_total": int(sum(self.rejected().values())),
            "latency_ms_p50": percentile_ms(lat, 50),
            "latency_ms_p99": percentile_ms(lat, 99),
            "latency_n": len(lat),
        }

    def health(self):
        stats = self.stats()
        degraded = self.ctrl.mode is Mode.ESTOP or bool(self.feedback.faults)
        return Health(
            process="bridge",
            status="degraded" if degraded else "ok",
            counters={k: int(v) for k, v in stats["counters"].items()},
            rejected=stats["rejected"],
            detail={
                "mode": stats["mode"],
                "latency_ms_p50": f"{stats['latency_ms_p50']:.1f}",
                "latency_ms_p99": f"{stats['latency_ms_p99']:.1f}",
                "latency_n": str(stats["latency_n"]),
                "driver": self.cfg.driver,
                "command_auth": "none" if self.verifier is None else "ed25519",
                "separation_reason": self.sep_cap.reason,
                "separation_cap_mps": f"{min(self.sep_cap.speed_mps, 99.0):.3f}",
                "separation_nearest_m": f"{min(self.sep_cap.nearest_m, 999.0):.2f}",
            },
        )

    # -- main loop --------------------------------------------------------------------
    def run(self) -> int:
        """Join the bus, run the control loop until stopped (then ramp to standstill), report; exit code."""
        sd = notifier()
        self._bus.stop = self.stop_event  # SIGTERM while waiting for the router ends the wait
        with self._bus as bus:
            state_pub, health_pub = self._endpoints(bus)
            log.info(
                "bridge running: robot %s, driver %s, commands from %s, watchdog %.2f s",
                self.robot_id, self.cfg.driver, ",".join(self.cfg.allowed_sources), self.cfg.watchdog_timeout_s,
            )
            print(f"bridge running: robot {self.robot_id} on site {self.site.site}", flush=True)
            sd.ready(f"bridge running: robot {self.robot_id}")
            self._control_loop(state_pub, health_pub, sd)
        return self._finish()

    def _endpoints(self, bus):
        """Subscribe commands and tracks (both verified when a key is set); -> (RobotState, Health) publishers."""
        keys, site = self._keys, self.site.site
        bus.subscriber(keys.command(site, self.robot_id), PlanCommand, callback=self._on_command,
                       verifier=self.verifier)
        if self.verifier is None:
            log.warning("bridge.command_public_key is not set: commands are NOT authenticated; any session "
                        "that can publish on %s can command the bed (within the limits)",
                        keys.command(site, self.robot_id))
        # the separation monitor believes only the central layer's (signed) tracks, as the gate its commands
        bus.subscriber(keys.tracks(site), Tracks, callback=self._on_tracks, verifier=self.verifier)
        return (bus.publisher(keys.robot_state(site, self.robot_id), RobotState),
                bus.publisher(keys.health(site, "bridge", self.robot_id), Health))

    def _control_loop(self, state_pub, health_pub, sd) -> None:
        """Tick at control_rate_hz, RobotState at state_rate_hz, Health every HEALTH_PERIOD_S, until the
        stop ramp has reached standstill (or overrun its time by STOP_GRACE_S)."""
        period = 1.0 / self.cfg.control_rate_hz
        state_period = 1.0 / self.cfg.state_rate_hz
        start = last = time.monotonic()
        next_state = next_health = start
        k = 0
        stopping_since = None
        while True:
            now = time.monotonic()
            if self.stop_event.is_set() and stopping_since is None:
                stopping_since = now
                self._shutting_down = True
                self.ctrl.request_stop(now)
                log.info("stop requested: ramping to standstill (%.2f s)", self.ctrl.time_to_stop())
            self.tick(now, now - last)
            last = now
            if now >= next_state:
                state_pub.put(self.robot_state(time.time_ns()))
                next_state += state_period
                if next_state < now:  # fell behind: do not burst
                    next_state = now + state_period
            if now >= next_health:
                health_pub.put(self.health())
                next_health = now + HEALTH_PERIOD_S
            if stopping_since is not None and self._stopped(now - stopping_since):
                state_pub.put(self.robot_state(time.time_ns()))
                health_pub.put(self.health())
                return
            sd.tick()  # systemd's watchdog: this loop is alive
            k += 1
            sleep = start + k * period - time.monotonic()
            if sleep > 0:
                time.sleep(sleep)
            else:
                start, k = time.monotonic(), 0  # overrun: restart the schedule

    def _stopped(self, stopping_for_s: float) -> bool:
        """The stop ramp is done: the wheels stand, or the ramp overran its time by STOP_GRACE_S."""
        return not np.any(self.ctrl.u[:2]) or stopping_for_s > self.ctrl.time_to_stop() + STOP_GRACE_S

    def _finish(self) -> int:
        """Release the driver, write --stats-json, print the summary line; the exit code."""
        self.driver.close()
        stats = self.stats()
        if self.stats_json is not None:
            self.stats_json.parent.mkdir(parents=True, exist_ok=True)
            self.stats_json.write_text(json.dumps(stats, indent=2))
        print(
            f"bridge stopped: accepted {stats['counters'].get('accepted', 0)}, rejected {stats['rejected_total']} "
            f"{stats['rejected']}, latency p50 {stats['latency_ms_p50']:.1f} ms p99 {stats['latency_ms_p99']:.1f} ms",
            flush=True,
        )
        return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sapcope bridge",
        description="Bed actuator bridge: obeys PlanCommands from the central layer only, enforces "
        "absolute and rate limits, stops the bed (ramp within the rate limits) when commands stop or "
        "expire, drives the actuator (simulated plant or serial board) and publishes RobotState at 20 Hz. "
        "SIGTERM/SIGINT: controlled stop and exit; SIGUSR1: latch e-stop; SIGUSR2: reset e-stop.",
    )
    add_site_arguments(p)
    p.add_argument("--robot", default=None, help="robot id (default: bridge.robot_id of the site)")
    p.add_argument("--stats-json", type=Path, default=None, help="write counters and latency here at exit")
    return p


def main(argv: list[str] | None = None, *, sim_driver: DriverFactory | None = None) -> int:
    """Run the bridge. `sim_driver` builds the simulated driver of a site whose `bridge.driver` is
    "sim" (`sapcope bridge` plugs in `sim.bed_driver.sim_driver`)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s bridge %(levelname)s %(message)s")  # no-op under `sapcope`
    try:
        site = site_from_args(args)
        bridge = site.bridge
        if args.robot is not None and args.robot != bridge.robot_id:
            bridge = bridge.model_copy(update={"robot_id": args.robot})
        check_limits_against_robot(bridge, site.robot, site.mpc.t_s)
        if bridge.driver == "sim" and sim_driver is None:
            raise ConfigError("bridge.driver = 'sim' needs the simulated bed plant: run the bridge with "
                              "`sapcope bridge` (which plugs in sim.bed_driver), or set bridge.driver = 'serial'")
    except (ConfigError, LimitsLooserThanRobot) as exc:
        print(f"sapcope bridge: {exc}", file=sys.stderr)
        return 2
    try:
        driver = sim_driver(site, bridge) if bridge.driver == "sim" else make_driver(bridge)
    except DriverError as exc:
        print(f"sapcope bridge: {exc}", file=sys.stderr)
        return EXIT_DEVICE
    try:
        node = BridgeNode(site, bridge, driver, stats_json=args.stats_json)
    except KeyFileError as exc:
        driver.close()
        print(f"sapcope bridge: bridge.command_public_key: {exc}", file=sys.stderr)
        return 2
    node.stop_event = stop_event()  # SIGTERM / SIGINT: controlled stop
    signal.signal(signal.SIGUSR1, lambda *_: node.request_estop(True))
    signal.signal(signal.SIGUSR2, lambda *_: node.request_estop(False))
    return node.run()


if __name__ == "__main__":
    raise SystemExit(main())
