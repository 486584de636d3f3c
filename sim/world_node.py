"""The simulated world process: `sapcope sim --site FILE --scenario NAME`.

Publishes `WorldTruth` (people's COCO-17 joints, positions, headings,
velocities, statures; the bed's pose and size) at `sim.truth_rate_hz` for the
edge nodes' virtual cameras and LiDARs, and consumes the bridge's
`RobotState`, so the pedestrians react to the real (simulated) plant that the
bridge drives, never to a planned trajectory.

    WorldModel (pure core, time as an argument)
        people: sim.scenarios.scenario(name, seed).pedestrians(hallway) (social force), or with
                `--pedestrians CSV` a replay of recorded people (sim.ped_replay: they do not
                react to the bed; the bed's start and goals stay the scenario's)
        joints: sim.skeleton.pose_joints(position, heading, speed, phase, body)
    shell: real-time loop at sim.physics_dt_s, truth at sim.truth_rate_hz,
           Health every second, WorldTruth.done when the scenario ends.

Scenario clock. The people start walking when the bed first reports mode
"running" (the whole chain edge -> central -> bridge is up), or after
`--start-timeout` seconds at the latest, so a slow start of one process does
not change the scenario. Until then the clock is frozen (people whose start
time is 0 stand at their starts).

The bed's pose is the bridge plant's, as reported in `RobotState`, but each
state passes `central_layer.plausibility.RobotStateScreen` first: a state that
jumps farther than the bed can drive in the time that passed, lies off the
map or is stamped ahead of the clock bound is not believed (counted in the
Health's `rejected` as `robot_state/<reason>`), so a forged state "at the
goal" on the bus can not end the scenario: "goal reached" is decided on the
pose the world tracked continuously from the bed's start.

The scenario ends when the bed is within `mpc.goal_tolerance_m` of its last
goal, or has stood still for a second within twice that (exit code 0), or at `--timeout` (default `sim.timeout_s`; exit code 3).
Either way the final truth carries `done=True` (published for half a second),
the Health message (`sapcope/<site>/health/sim/world`, every second and at the
end) says `goal_reached`, `outcome`, the scenario time `t_s` and `started_ns`
(the wall-clock stamp at which the scenario clock started: truth stamped
earlier is the frozen pre-start scene), and, with `--record FILE.npz`, the run is saved as
`t (T,)`, `robot (T, 3)`, `u (T, 4)` (the bridge's applied input),
`humans (T, H, 3)` [x, y, heading] (NaN when absent),
`robot_length`, `robot_width`, `human_radius`, `completed`, `scenario`, `seed`:
the planner bench's trajectory format, so the same metrics apply.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from central_layer.plausibility import RobotStateScreen
from schemas import keys
from schemas.bus import Bus, RateLimitedLog
from schemas.errors import ConfigError
from schemas.geometry import HallwayGeometry
from schemas.messages import Header, Health, RobotState, WorldTruth
from schemas.shell.sd_notify import notifier
from schemas.shell.signals import stop_event
from schemas.shell.site_args import add_site_arguments, site_from_args
from sim.crowds import free_space_override
from sim.hallway import hallway_geometry
from sim.ped_replay import PedestrianReplay
from sim.scenarios import scenario
from sim.skeleton import advance_phase, pose_joints, sample_bodies

log = logging.getLogger("sapcope.sim")

EXIT_DONE, EXIT_TIMEOUT = 0, 3


@dataclass
class TruthArrays:
    """People present at one instant: ids (P,), joints (P,17,3), position (P,2),
    yaw (P,), velocity (P,2), stature (P,)."""

    person_id: np.ndarray
    joints: np.ndarray
    position: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    stature: np.ndarray


class WorldModel:
    """Pedestrians + their skeletons; pure (no clock, no I/O)."""
    def __init__(self, scenario, hallway, seed: int = 0, people=None) -> None:
        self.scenario = scenario
        # people: the scenario's social-force walkers, or a replay (sim.ped_replay.PedestrianReplay)
        self.peds = scenario.pedestrians(hallway) if people is None else people
        n = len(self.peds.ids)
        rng = np.random.default_rng([int(seed), 17])
        self.bodies = sample_bodies(n, rng)
        self.phase = rng.uniform(0.0, 2 * np.pi, n)
        self.t = 0.0

    @property
    def n_people(self) -> int:
        return int(self.bodies.n)

    def step(self, dt: float, robot_pose: np.ndarray, robot_size, robot_velocity: np.ndarray) -> None:
        """Advance people by dt [s]; they react to the robot rectangle at robot_pose (3,)."""
        self.peds.step(dt, robot_pose=robot_pose, robot_size=robot_size, robot_velocity=robot_velocity)
        speed = np.linalg.norm(self.peds.vel, axis=1)
        self.phase = advance_phase(self.phase, speed, self.bodies, dt)
        self.t += dt

    def truth(self) -> TruthArrays:
        idx = np.flatnonzero(self.peds.active)
        pos = self.peds.pos[idx]
        vel = self.peds.vel[idx]
        heading = self.peds.heading[idx]
        speed = np.linalg.norm(vel, axis=1)
        joints = (
            pose_joints(pos, heading, speed, self.phase[idx], self.bodies.select(idx))
            if len(idx)
            else np.zeros((0, 17, 3))
        )
        return TruthArrays(
            person_id=self.peds.ids[idx].astype(np.int64),
            joints=joints,
            position=pos.copy(),
            yaw=heading.copy(),
            velocity=vel.copy(),
            stature=self.bodies.stature[idx].copy(),
        )

    def humans_row(self) -> np.ndarray:
        """(H, 3) [x, y, heading] of every scenario person, NaN when absent."""
        row = np.full((self.n_people, 3), np.nan)
        act = self.peds.active
        row[act, :2] = self.peds.pos[act]
        row[act, 2] = self.peds.heading[act]
        return row


STOPPED_SPEED = 0.02  # m/s
STOPPED_FOR_S = 1.0


def goal_reached(robot_pose: np.ndarray, goal: np.ndarray, tolerance: float, stopped_s: float = 0.0) -> bool:
    """d = |p_robot - p_goal|: reached if d <= tolerance, or if the bed has stood
    still for STOPPED_FOR_S within 2 x tolerance (the planner ends its route at
    `tolerance` of the goal as it estimates it; plant noise may leave it just outside)."""
    d = float(np.hypot(*(np.asarray(robot_pose[:2], dtype=float) - np.asarray(goal, dtype=float))))
    return d <= tolerance or (d <= 2.0 * tolerance and stopped_s >= STOPPED_FOR_S)


class WorldNode:
    """The shell: bus, real-time loop, recording."""
    def __init__(self, site, scenario_name: str, seed: int, *, timeout_s: float, start_timeout_s: float,
                 wait_for_robot: bool, record: Path | None, pedestrians: Path | None = None) -> None:
        self.site = site
        people = None
        if pedestrians is not None:
            people = PedestrianReplay.load(pedestrians)   # ReplayFileError (a ValueError) names the file
            warn = {k: v for k, v in people.warnings.items() if v}
            if warn:
                log.warning("replay %s: %s", pedestrians, ", ".join(f"{k} {v}" for k, v in warn.items()))
        self.scenario = scenario(scenario_name if pedestrians is None else site.sim.scenario, seed=seed)
        if pedestrians is not None:
            self.scenario.name = Path(pedestrians).stem
        self.model = WorldModel(self.scenario, hallway_geometry(site.hallway), seed, people)
        self.robot_id = site.central.robot_id
        self.robot_size = np.array([site.robot.length_m, site.robot.width_m])
        self.robot_pose = np.asarray(self.scenario.robot_start, dtype=float).copy()
        self.robot_velocity = np.zeros(2)
        self.robot_u = np.zeros(4)
        self.goal = np.asarray(self.scenario.goals[-1], dtype=float)
        self.tolerance = site.mpc.goal_tolerance_m

        self.robot_screen = RobotStateScreen(HallwayGeometry.from_config(site.hallway), site.plausibility,
                                             site.tracker, site.robot.v_max)
        self.rejected: dict[str, int] = {}

        self._reject_log = RateLimitedLog("sim world", site.plausibility.log_every_s)
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self.wait_for_robot = wait_for_robot
        self.record_path = record
        self.stop_event = threading.Event()
        self.states_seen = 0
        self.stopped_s = 0.0
        self.started_ns = 0
        self._rec_t: list[float] = []
        self._rec_robot: list[np.ndarray] = []
        self._rec_humans: list[np.ndarray] = []
        self._rec_u: list[np.ndarray] = []

    def _truth_message(self, stamp_ns: int, done: bool):
        tr = self.model.truth()
        return WorldTruth(
            header=Header(capture_ns=stamp_ns),
            stamp_ns=stamp_ns,
            person_id=tr.person_id,
            joints=tr.joints,
            position=tr.position,
            yaw=tr.yaw,
            velocity=tr.velocity,
            stature_m=tr.stature,
            robot_pose=self.robot_pose.copy(),
            robot_size=self.robot_size.copy(),
            done=done,
        )

    def _screen_state(self, state) -> bool:
        """True if the RobotState is believed (see module docstring); counted by reason if not."""
        reason = self.robot_screen.check(np.asarray(state.pose, float), state.stamp_ns * 1e-9, time.time_ns() * 1e-9)
        if reason is None:
            return True
        key = f"robot_state/{reason}"
        self.rejected[key] = self.rejected.get(key, 0) + 1
        self._reject_log.event(key, f"robot state {reason}: pose {np.round(np.asarray(state.pose), 2).tolist()}",
                               time.monotonic())
        return False

    def _apply_state(self, state) -> bool:
        """Take the latest RobotState; True if the bed reports running."""
        self.states_seen += 1
        self.robot_pose = np.asarray(state.pose, dtype=float).copy()
        self.robot_velocity = np.asarray(state.velocity[:2], dtype=float).copy()
        self.robot_u = np.asarray(state.commanded, dtype=float).copy()
        return state.mode == "running"

    def run(self) -> int:
        cfg = self.site.sim
        site = self.site.site

        sd = notifier()
        with Bus(self.site.zenoh, site=site, process="sim", source="world", stop=self.stop_event) as bus:
            truth_pub = bus.publisher(keys.truth(site), WorldTruth)
            health_pub = bus.publisher(keys.health(site, "sim", "world"), Health)
            state_sub = bus.subscriber(keys.robot_state(site, self.robot_id), RobotState, key_check=keys.robot_match)
            print(f"sim running: scenario {self.scenario.name} seed {self.scenario.seed}, "
                  f"{self.model.n_people} people, robot {self.robot_id}", flush=True)
            dt = cfg.physics_dt_s
            truth_period = 1.0 / cfg.truth_rate_hz
            t0 = time.monotonic()
            self.robot_screen.anchor(self.robot_pose, time.time_ns() * 1e-9)  # the bed starts where the scenario says
            started_at = None if self.wait_for_robot else t0
            if started_at is not None:
                self.started_ns = time.time_ns()
            next_truth = next_health = t0
            result = None
            while not self.stop_event.is_set():
                now = time.monotonic()
                believed = [s for s in state_sub.drain() if self._screen_state(s)]
                state = believed[-1] if believed else None
                if state is not None and self._apply_state(state) and started_at is None:
                    started_at, self.started_ns = now, time.time_ns()
                    log.info("bed is running: scenario clock starts")
                if started_at is None and now - t0 > self.start_timeout_s:
                    started_at, self.started_ns = now, time.time_ns()
                    log.warning("no running bed after %.0f s: starting the scenario anyway", self.start_timeout_s)
                if started_at is not None:
                    while self.model.t + dt <= now - started_at:
                        self.model.step(dt, self.robot_pose, self.robot_size, self.robot_velocity)
                        moving = np.hypot(*self.robot_velocity) > STOPPED_SPEED
                        self.stopped_s = 0.0 if moving else self.stopped_s + dt
                    if goal_reached(self.robot_pose, self.goal, self.tolerance, self.stopped_s):
                        result = EXIT_DONE
                    elif self.model.t >= self.timeout_s:
                        result = EXIT_TIMEOUT
                if now >= next_truth:
                    truth_pub.put(self._truth_message(time.time_ns(), done=result is not None))
                    if started_at is not None:
                        self._rec_t.append(self.model.t)
                        self._rec_robot.append(self.robot_pose.copy())
                        self._rec_humans.append(self.model.humans_row())
                        self._rec_u.append(self.robot_u.copy())
                    next_truth = max(next_truth + truth_period, now)
                if now >= next_health:
                    health_pub.put(self._health(Health, bus, result))
                    next_health = now + 1.0
                    self._save(False, final=False)  # a SIGKILL loses at most the last second
                if result is not None:
                    break
                sd.tick()  # systemd's watchdog: this loop is alive
                time.sleep(max(0.0, min(dt, next_truth - time.monotonic())))
            if result is not None:  # tell everyone the scenario is over, for half a second
                end = time.monotonic() + 0.5
                health_pub.put(self._health(Health, bus, result))
                while time.monotonic() < end:
                    truth_pub.put(self._truth_message(time.time_ns(), done=True))
                    time.sleep(truth_period)
                health_pub.put(self._health(Health, bus, result))
        self._save(result == EXIT_DONE, final=True)
        outcome = {EXIT_DONE: "goal reached", EXIT_TIMEOUT: "timeout", None: "stopped"}[result]
        print(f"sim finished: {outcome} at t = {self.model.t:.1f} s", flush=True)
        return EXIT_DONE if result is None else result

    def _health(self, health_type, bus, result):
        """Health with the scenario's progress: detail `goal_reached` ("true"/"false"),
        `outcome` (running | goal_reached | timeout), `started_ns` (wall ns when the
        scenario clock started, "0" before), `t_s` (scenario time)."""
        outcome = {None: "running", EXIT_DONE: "goal_reached", EXIT_TIMEOUT: "timeout"}[result]
        return health_type(
            process="sim",
            counters={"people_present": int(self.model.peds.active.sum()), "robot_states": self.states_seen,
                      **{f"replay_{k}": int(v) for k, v in getattr(self.model.peds, "warnings", {}).items()}},
            rejected={**bus.rejected(), **self.rejected},
            detail={
                "scenario": self.scenario.name,
                "seed": str(self.scenario.seed),
                "t_s": f"{self.model.t:.2f}",
                "started_ns": str(self.started_ns),
                "goal_reached": "true" if result == EXIT_DONE else "false",
                "outcome": outcome,
            },
        )

    def _save(self, completed: bool, *, final: bool) -> None:
        """Write the recording so far; ``final`` False: a snapshot during the run
        (``partial`` True). Written to a temporary file and renamed over the
        previous one, so the file on disk is always a whole, readable npz."""
        if self.record_path is None:
            return
        path = self.record_path if self.record_path.suffix == ".npz" else self.record_path.with_name(
            self.record_path.name + ".npz")  # as numpy names it
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        with open(tmp, "wb") as f:
            self._write_npz(f, completed, partial=not final)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def _write_npz(self, f, completed: bool, *, partial: bool) -> None:
        n = self.model.n_people
        np.savez_compressed(
            f,
            t=np.asarray(self._rec_t, dtype=float),
            robot=np.asarray(self._rec_robot, dtype=float).reshape(-1, 3),
            u=np.asarray(self._rec_u, dtype=float).reshape(-1, 4),
            humans=np.asarray(self._rec_humans, dtype=float).reshape(-1, n, 3),
            robot_length=float(self.robot_size[0]),
            robot_width=float(self.robot_size[1]),
            human_radius=float(self.site.robot.human_radius_m),
            completed=bool(completed),
            partial=bool(partial),
            scenario=self.scenario.name,
            seed=int(self.scenario.seed),
        )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sapcope sim",
        description="Simulated world: pedestrians (social force) with walking COCO-17 skeletons, published "
        "as WorldTruth for the edge nodes' virtual sensors; the bed's pose comes from the bridge's "
        "RobotState so people react to the real plant. Ends when the bed reaches its last goal "
        "(exit 0) or at the timeout (exit 3).",
    )
    add_site_arguments(p)
    p.add_argument("--scenario", default=None, help="2p, 4p or 6p (default: sim.scenario of the site)")
    p.add_argument("--pedestrians", type=Path, default=None,
                   help="replay recorded people from a CSV t,id,x,y instead of the scenario's walkers (they do not "
                   "yield; the bed's start and goals stay the scenario's)")
    p.add_argument("--free-space", default=None, metavar="X0,Y0,X1,Y1[;...]",
                   help="free-space rectangles (replaces the site's [hallway]; the other processes need the same)")
    p.add_argument("--seed", type=int, default=None, help="scenario seed (default: sim.seed)")
    p.add_argument("--timeout", type=float, default=None, help="scenario time limit [s] (default: sim.timeout_s)")
    p.add_argument("--start-timeout", type=float, default=60.0,
                   help="start the scenario clock after this long even if the bed is not running [s]")
    p.add_argument("--no-wait", action="store_true", help="start the scenario clock at once")
    p.add_argument("--record", type=Path, default=None, help="save the run's trajectories to this .npz")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s sim %(levelname)s %(message)s")  # no-op under `sapcope`

    try:
        if args.free_space:
            args.overrides.append(free_space_override(args.free_space))
        site = site_from_args(args)
        node = WorldNode(
            site,
            args.scenario or site.sim.scenario,
            site.sim.seed if args.seed is None else args.seed,
            timeout_s=site.sim.timeout_s if args.timeout is None else args.timeout,
            start_timeout_s=args.start_timeout,
            wait_for_robot=not args.no_wait,
            record=args.record,
            pedestrians=args.pedestrians,
        )
    except (ConfigError, ValueError) as exc:
        print(f"sapcope sim: {exc}", file=sys.stderr)
        return 2
    node.stop_event = stop_event()  # SIGTERM / SIGINT end the world
    return node.run()


if __name__ == "__main__":
    raise SystemExit(main())
