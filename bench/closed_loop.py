"""The closed loop of the planning benches (`bench planner`, `bench crowd`, `bench pareto`).

One run (`run_episode`): planner at 1/T_s (10 Hz), the bed plant and the people at a finer
step (``plant_dt``), on a simulated clock. ``people`` is anything with

    step(dt, robot_pose (3,), robot_size (length, width), robot_velocity (2,))
    observe() -> (ids (H,), states (H, 5) [x, y, yaw, v, omega])   what the planner sees
    truth()   -> (ids, states)   optional: the true people, recorded and scored (default: observe())
    position_std() -> (H,)       optional: position sd [m] of the last observe() (the safety filter's)

(`sim.pedestrians.PedestrianSim` and `sim.ped_replay.PedestrianReplay` give the truth to the
planner; `sim.perceived_people.PerceivedPeople` gives it the central layer's tracks.)
`run_runs` repeats a case over seeds and scores every run (`central_layer.planning.metrics`);
`summary` is the planner table's row of a list of runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app_layer.separation import SeparationMonitor
from central_layer.planning.metrics import RunMetrics, run_metrics
from central_layer.planning.planner import METHODS, Planner
from schemas import kinematics as kin
from schemas.config import load_site
from schemas.config.bridge import BridgeConfig
from schemas.config.planning import BaselinesConfig, MPCConfig, PSFieldConfig, RobotConfig
from schemas.config.safety import SafetyConfig
from schemas.config.world import HallwayConfig
from sim.bed_plant import BedPlant
from sim.hallway import hallway_geometry

DEFAULT_SITE = Path(__file__).resolve().parent.parent / "deploy" / "site.toml"


@dataclass
class PlanningSetup:
    robot: RobotConfig
    mpc: MPCConfig
    ps: PSFieldConfig
    baselines: BaselinesConfig
    hallway: HallwayConfig
    safety: SafetyConfig = SafetyConfig()
    bridge: BridgeConfig = BridgeConfig()

    @staticmethod
    def default() -> "PlanningSetup":
        """The built-in defaults of the config models."""
        return PlanningSetup(RobotConfig(), MPCConfig(), PSFieldConfig(), BaselinesConfig(), HallwayConfig())

    @staticmethod
    def from_site(path: Path | str = DEFAULT_SITE, overrides: list[str] | None = None) -> "PlanningSetup":
        """The planning sections of a site config (what ``sapcope central`` runs)."""
        site = load_site(Path(path), list(overrides or []))
        return PlanningSetup(site.robot, site.mpc, site.ps_field, site.baselines, site.hallway, site.safety,
                             site.bridge)


VARIANTS = ("filter", "nofilter", "constraint", "both", "monitor")


@dataclass(frozen=True)
class MethodSpec:
    """A planner method with its safety layers: ``proposed``, ``proposed:nofilter:monitor``, ..."""

    name: str
    method: str
    filter: bool
    mode: str
    monitor: bool

    @staticmethod
    def parse(text: str, setup: "PlanningSetup") -> "MethodSpec":
        base, *opts = [x.strip() for x in text.split(":")]
        if base not in METHODS:
            raise ValueError(f"unknown method {base!r}; choose from {', '.join(METHODS)}")
        bad = [o for o in opts if o not in VARIANTS]
        if bad:
            raise ValueError(f"method {text!r}: unknown variant(s) {', '.join(bad)}; choose from {', '.join(VARIANTS)}")
        filt = setup.safety.enabled if base == "proposed" else False
        mode = setup.safety.mode
        for o in opts:
            if o == "filter":
                filt = True
            elif o == "nofilter":
                filt = False
            elif o in ("constraint", "both"):
                filt, mode = True, o
        return MethodSpec(text, base, filt, mode, "monitor" in opts)

    def safety(self, setup: "PlanningSetup") -> SafetyConfig | None:
        return setup.safety.model_copy(update={"enabled": True, "mode": self.mode}) if self.filter else None


@dataclass
class Episode:
    t: np.ndarray            # (T,)
    robot: np.ndarray        # (T, 3)
    u: np.ndarray            # (T, 4) applied (commanded) input held over each sample
    humans: np.ndarray       # (T, H, 3)
    solve_ms: np.ndarray     # (steps,)
    status: list
    reached: bool
    wall_contact: bool
    safety: dict | None = None       # filter interventions {"slowed", "brake"}
    monitor: dict | None = None      # monitor interventions by reason


def run_episode(setup: PlanningSetup, method: str | MethodSpec, people, robot_start, waypoints, *, seed: int,
                time_limit: float, plant_dt: float = 0.02, n_humans: int | None = None,
                human_ids=None) -> Episode:
    """One closed-loop run of ``people`` (see the module docstring) and the bed from ``robot_start`` (3,) along
    ``waypoints`` (W, 2). ``method``: a name (the default layers of ``MethodSpec.parse``) or a ``MethodSpec``.
    The episode records the true people (``truth()``); the planner and the monitor get ``observe()``."""
    spec = method if isinstance(method, MethodSpec) else MethodSpec.parse(method, setup)
    geom = hallway_geometry(setup.hallway)
    planner = Planner(setup.robot, setup.mpc, setup.ps, setup.baselines, geom, method=spec.method,
                      safety=spec.safety(setup))
    planner.set_route(np.asarray(waypoints, float))
    monitor = None
    if spec.monitor:
        monitor = SeparationMonitor(setup.bridge.separation.model_copy(update={"enabled": True}),
                                    setup.robot.length_m, setup.robot.width_m)
        rate = np.asarray(setup.bridge.rate_limit, float)
        u_bridge = np.zeros(4)
    plant = BedPlant(setup.robot, seed=seed + 7919, pose=robot_start)
    size = (setup.robot.length_m, setup.robot.width_m)
    t_s = setup.mpc.t_s
    n_sub = max(int(round(t_s / plant_dt)), 1)
    dt = t_s / n_sub
    ids_all = list(human_ids) if human_ids is not None else list(range(n_humans or 0))
    col = {int(i): j for j, i in enumerate(ids_all)}
    T_rec, R_rec, U_rec, H_rec, solve, status = [], [], [], [], [], []
    u_applied = np.zeros(4)
    state = plant.state()
    t = 0.0
    reached = False
    wall = False
    steps = int(np.ceil(time_limit / t_s))
    for _ in range(steps):
        _, hs, std = _seen(people)
        res = planner.step(t, state.pose, u_applied, hs, std)
        solve.append(res.solve_ms)
        status.append(res.status)
        if res.done:
            reached = True
            _record(T_rec, R_rec, U_rec, H_rec, t, state.pose, res.u0, *_truth(people), col, len(ids_all))
            break
        u_applied = res.u0
        for _k in range(n_sub):
            _, hs, _ = _seen(people) if monitor is not None else (None, None, None)
            vel = kin.derivatives(plant.pose, plant.u, setup.robot.l_f, setup.robot.l_r)[:2]
            u_out = u_applied
            if monitor is not None:
                # as the bridge: the monitor's cap on the commanded input, then the rate limiter
                ns = int(round(t * 1e9))
                monitor.update_tracks(ns, hs, np.zeros(len(hs), np.uint8), np.ones(len(hs), bool))
                go = kin.derivatives(plant.pose, u_applied, setup.robot.l_f, setup.robot.l_r)[:2]
                cap = monitor.cap(plant.pose, vel, ns, travel_dir=go)
                u_lim = monitor.limit(u_applied, cap)
                u_bridge = np.clip(u_lim, u_bridge - rate * dt, u_bridge + rate * dt)
                u_out = u_bridge
            _record(T_rec, R_rec, U_rec, H_rec, t, state.pose, u_out, *_truth(people), col, len(ids_all))
            people.step(dt, plant.pose.copy(), size, vel)
            state = plant.step(u_out, dt)
            t += dt
            if not wall and not geom.footprint_inside(state.pose, *size):
                wall = True
        if monitor is not None:
            u_applied = u_bridge.copy()   # the planner sees what the bridge commands (RobotState.commanded)
    return Episode(np.array(T_rec), np.array(R_rec), np.array(U_rec), np.array(H_rec).reshape(len(T_rec), len(ids_all), 3),
                   np.array(solve), status, reached, wall,
                   dict(planner.safety.interventions) if planner.safety is not None else None,
                   dict(monitor.interventions) if monitor is not None else None)


def _seen(people):
    """What the planner sees: ids (H,), states (H, 5) and their position sd (H,) [m] or None."""
    ids, hs = people.observe()
    return ids, hs, (people.position_std() if hasattr(people, "position_std") else None)


def _truth(people):
    """The true people: ids (H,), states (H, 5)."""
    return people.truth() if hasattr(people, "truth") else people.observe()


def _record(T, R, U, H, t, pose, u, ids, hs, col, n):
    T.append(t)
    R.append(np.array(pose, float))
    U.append(np.array(u, float))
    h = np.full((n, 3), np.nan)
    for i, s in zip(ids, hs):
        j = col.get(int(i))
        if j is not None:
            h[j] = s[:3]
    H.append(h)


def summary(scen: str, method: str, metrics: list, solve_ms: np.ndarray, episodes: list | None = None) -> dict:
    """The planner table's row of the runs ``metrics`` (RunMetrics) of one scenario and method."""
    c = np.array([m.clearance_m for m in metrics], float)
    c = np.where(np.isfinite(c), c, np.nan)
    d = np.array([m.distance_m for m in metrics])
    tt = np.array([m.time_s for m in metrics])
    it = np.array([m.intimate_time_s for m in metrics])
    f = lambda a: float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")
    s = lambda a: float(np.nanstd(a)) if np.isfinite(a).any() else float("nan")
    return {
        "scenario": scen, "method": method, "runs": len(metrics),
        "successes": int(sum(m.success for m in metrics)),
        "reached": int(sum(m.reached for m in metrics)),
        "collisions": int(sum(m.collisions for m in metrics)),
        "contacts": int(sum(m.contacts for m in metrics)),
        "moving_contacts": int(sum(m.moving_contacts for m in metrics)),
        "avoidable_contacts": int(sum(m.avoidable_contacts for m in metrics)),
        "stopped_time_s": f(np.array([m.stopped_time_s for m in metrics])),
        "safety_slowed": int(sum((e.safety or {}).get("slowed", 0) for e in episodes or [])),
        "safety_brake": int(sum((e.safety or {}).get("brake", 0) for e in episodes or [])),
        "monitor_interventions": int(sum(sum((e.monitor or {}).values()) for e in episodes or [])),
        "clearance_mean_m": f(c), "clearance_std_m": s(c),
        "distance_mean_m": f(d), "distance_std_m": s(d),
        "time_mean_s": f(tt), "time_std_s": s(tt),
        "intimate_time_s": f(it),
        "solve_ms_p50": float(np.percentile(solve_ms, 50)) if solve_ms.size else float("nan"),
        "solve_ms_p99": float(np.percentile(solve_ms, 99)) if solve_ms.size else float("nan"),
        "solve_ms_max": float(solve_ms.max()) if solve_ms.size else float("nan"),
    }


def parse_floats(s: str, n: int, name: str) -> np.ndarray:
    """``n`` comma-separated finite numbers of option ``--name``; SystemExit naming it otherwise."""
    try:
        v = np.array([float(x) for x in s.split(",")])
    except ValueError:
        raise SystemExit(f"--{name} must be {n} comma-separated numbers, got {s!r}") from None
    if len(v) != n or not np.isfinite(v).all():
        raise SystemExit(f"--{name} must be {n} comma-separated finite numbers, got {s!r}")
    return v


def episode_metrics(setup: PlanningSetup, ep: Episode) -> RunMetrics:
    """The metrics of one run against the true people it recorded."""
    return run_metrics(ep.t, ep.robot, ep.humans, setup.robot.length_m, setup.robot.width_m,
                       setup.robot.human_radius_m, reached=ep.reached, wall_contact=ep.wall_contact)


def run_runs(setup: PlanningSetup, spec: str | MethodSpec, case, runs: int, *, seed: int = 0,
             plant_dt: float = 0.02, on_run=None) -> tuple[list[RunMetrics], list[Episode]]:
    """``runs`` runs of one case (seeds ``seed``..``seed + runs - 1``), each scored.

    ``case(seed)`` -> (people, robot_start (3,), waypoints (W, 2), H, ids or None, time limit [s]);
    ``on_run(r, episode, metrics)`` is called after run r (progress, per-run files)."""
    metrics, eps = [], []
    for r in range(runs):
        people, start, wps, H, ids, tl = case(seed + r)
        ep = run_episode(setup, spec, people, start, wps, seed=seed + r, time_limit=tl, plant_dt=plant_dt,
                         n_humans=H, human_ids=ids)
        met = episode_metrics(setup, ep)
        metrics.append(met)
        eps.append(ep)
        if on_run is not None:
            on_run(r, ep, met)
    return metrics, eps
