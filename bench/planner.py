"""`sapcope bench planner`: the paper's planning table on the simulated hallway.

Closed loop in-process with a simulated clock, on the true human states (the
tracker is not in the loop): planner at 1/T_s (10 Hz), bed plant and
pedestrians at a finer step (``--plant-dt``, default 0.02 s).

    sapcope bench planner --humans 2,4,6 --runs 10 --methods sfm,mpc_pf,proposed --json out.json

The robot, MPC, PS field, baselines and hallway come from the site config (``--site``, default
deploy/site.toml): the table describes the planner configuration the deployed system runs.
    sapcope bench planner --pedestrians walk.csv --start 1.5,0,0 --goal 14.25,0 --json out.json

Replayed people do not yield; give their free space without a site file:
    sapcope bench planner --pedestrians sim/data/crowds/eth.csv --free-space -8,-3.5,15,13.5 \
        --start 6,-0.5,1.5708 --goal 6,11 --json out.json

Methods: ``sfm``, ``mpc_pf``, ``proposed``, each optionally with variants after colons:
``:filter`` / ``:nofilter`` (the braking-safe filter, ``[safety]``; default: on for ``proposed``
as the site config says, off for the two baselines, which stay the published methods),
``:constraint`` / ``:both`` (``[safety] mode``), ``:monitor`` (the bridge's speed-and-separation
monitor, ``app_layer.separation``, run in the loop as the bridge runs it: on the true people as
Tracks, before the bridge's rate limiter, at the plant step), e.g. ``proposed:nofilter:monitor``.

Rows (one per scenario x method): scenario, method, runs, successes (reached with no moving
contact), reached, collisions, contacts, moving_contacts, avoidable_contacts (sums over runs;
``central_layer.planning.metrics``), stopped_time_s (mean), safety_slowed / safety_brake
(filter interventions, sum), monitor_interventions (sum), clearance_mean_m, clearance_std_m
(of each run's minimum clearance), distance_*, time_* (travelled), intimate_time_s (mean per
run), solve_ms_p50/p99/max (planner compute time per step). Beside the JSON: ``<stem>_trajectories_<scenario>.png``
(first run of every method, like the paper's figures) and ``<stem>_compute.png``
(violin plot of compute time per scenario and method). ``--out DIR`` writes every
run as ``DIR/<scenario>_<method>_<run>.npz``: t (T,), robot (T,3), u (T,4) applied
inputs, humans (T,H,3) [x, y, yaw] (NaN when absent), robot_length, robot_width,
human_radius; plus ``DIR/<scenario>_<method>_<run>_metrics.json`` with every metric.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas import kinematics as kin
from schemas.config import load_site
from central_layer.planning.metrics import run_metrics
from central_layer.planning.planner import METHODS, Planner
from schemas.config.planning import BaselinesConfig, MPCConfig, PSFieldConfig, RobotConfig
from schemas.config.bridge import BridgeConfig
from schemas.config.safety import SafetyConfig
from schemas.config.world import HallwayConfig
from sim.bed_plant import BedPlant
from sim.hallway import hallway_geometry
from sim.ped_replay import PedestrianReplay
from sim.scenarios import GOAL_1, GOAL_2, scenario

from bench.common import Progress, json_safe, write_json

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
    """One closed-loop run; ``people`` has ``step(dt, robot_pose, robot_size, robot_velocity)`` and ``observe()``.
    ``method``: a name (the default layers of ``MethodSpec.parse``) or a ``MethodSpec``."""
    spec = method if isinstance(method, MethodSpec) else MethodSpec.parse(method, setup)
    geom = hallway_geometry(setup.hallway)
    planner = Planner(setup.robot, setup.mpc, setup.ps, setup.baselines, geom, method=spec.method,
                      safety=spec.safety(setup))
    planner.set_route(np.asarray(waypoints, float))
    monitor = None
    if spec.monitor:
        from app_layer.separation import SeparationMonitor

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
        ids, hs = people.observe()
        res = planner.step(t, state.pose, u_applied, hs)
        solve.append(res.solve_ms)
        status.append(res.status)
        if res.done:
            reached = True
            _record(T_rec, R_rec, U_rec, H_rec, t, state.pose, res.u0, ids, hs, col, len(ids_all))
            break
        u_applied = res.u0
        for _k in range(n_sub):
            ids, hs = people.observe()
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
            _record(T_rec, R_rec, U_rec, H_rec, t, state.pose, u_out, ids, hs, col, len(ids_all))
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


def _summary(scen: str, method: str, metrics: list, solve_ms: np.ndarray, episodes: list | None = None) -> dict:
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


def _plot_trajectories(path: Path, scen: str, geom, episodes: dict, robot: RobotConfig,
                       waypoints: np.ndarray | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from schemas.geometry import footprint_corners_body, to_world
    from sim.hallway import draw_hallway

    methods = list(episodes)
    fig, axes = plt.subplots(1, len(methods), figsize=(5.0 * len(methods), 4.6), squeeze=False)
    colors = {"proposed": "tab:red", "mpc_pf": "tab:blue", "sfm": "tab:green"}
    for ax, m in zip(axes[0], methods):
        ep = episodes[m]
        draw_hallway(ax, geom)
        ax.plot(ep.robot[:, 0], ep.robot[:, 1], color=colors.get(m, "k"), lw=2, label=f"bed ({m})")
        corners = footprint_corners_body(robot.length_m, robot.width_m)
        for i in range(0, len(ep.t), max(len(ep.t) // 12, 1)):
            ax.add_patch(Polygon(to_world(ep.robot[i], corners), closed=True, fill=False,
                                 edgecolor=colors.get(m, "k"), alpha=0.45, lw=0.8))
        for h in range(ep.humans.shape[1]):
            xy = ep.humans[:, h, :2]
            ok = np.isfinite(xy).all(1)
            if ok.any():
                ax.plot(xy[ok, 0], xy[ok, 1], "--", lw=1, color="0.35")
                ax.plot(xy[ok, 0][0], xy[ok, 1][0], "o", ms=4, color="0.35")
        for g in (np.stack([GOAL_1, GOAL_2]) if waypoints is None else np.asarray(waypoints)[1:]):
            ax.plot(*g, "k*", ms=9)
        ax.set_aspect("equal")
        ax.set_xlim(geom.rects[:, 0].min() - 0.5, geom.rects[:, 1].max() + 0.5)
        ax.set_ylim(geom.rects[:, 2].min() - 0.5, geom.rects[:, 3].max() + 0.5)
        ax.set_title(f"{scen}: {m}")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_compute(path: Path, solve: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in solve if len(solve[k])]
    if not keys:
        return
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(keys)), 4))
    ax.violinplot([solve[k] for k in keys], showmedians=True)
    ax.set_xticks(range(1, len(keys) + 1), [f"{s}\n{m}" for s, m in keys], fontsize=8)
    ax.set_ylabel("planner compute time per step [ms]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _floats(s: str, n: int, name: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in s.split(",")])
    except ValueError:
        raise SystemExit(f"--{name} must be {n} comma-separated numbers, got {s!r}") from None
    if len(v) != n or not np.isfinite(v).all():
        raise SystemExit(f"--{name} must be {n} comma-separated finite numbers, got {s!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sapcope bench planner",
        description="Planning table of the paper: built-in hallway scenarios (2p, 4p, 6p) or a replayed "
        "pedestrian CSV, closed loop with the bed plant, methods sfm / mpc_pf / proposed.",
    )
    p.add_argument("--humans", default="2,4,6", help="built-in scenarios by participant count, e.g. 2,4,6")
    p.add_argument("--runs", type=int, default=10, help="runs (seeds) per scenario and method")
    p.add_argument("--methods", default="sfm,mpc_pf,proposed", help=f"comma list from {','.join(METHODS)}")
    p.add_argument("--json", required=True, type=Path, help="output JSON path")
    p.add_argument("--site", type=Path, default=DEFAULT_SITE,
                   help="site config whose [robot] [mpc] [ps_field] [baselines] [hallway] are used "
                   "(default deploy/site.toml)")
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                   help="config override, e.g. mpc.ps_weight=20")
    p.add_argument("--pedestrians", type=Path, help="CSV t,id,x,y of recorded people (replaces --humans)")
    p.add_argument("--free-space", metavar="X0,Y0,X1,Y1[;...]",
                   help="free-space rectangles of a replay (replaces the site's [hallway]), e.g. -8,-3.5,15,13.5")
    p.add_argument("--start", help="robot start X,Y,YAW for --pedestrians (default 1.5,0,0)")
    p.add_argument("--goal", help="robot goal X,Y for --pedestrians (default: goal 1 then goal 2 of the hallway)")
    p.add_argument("--out", type=Path, help="directory for per-run trajectories (.npz) and metrics")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--plant-dt", type=float, default=0.02, help="plant and pedestrian step [s]")
    p.add_argument("--time-limit", type=float, default=90.0, help="run timeout [s]")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.runs < 1:
        print("error: --runs must be >= 1", file=sys.stderr)
        return 2
    overrides = list(args.overrides)
    if args.free_space:
        from sim.crowds import FreeSpaceError, free_space_override
        try:
            overrides.append(free_space_override(args.free_space))
        except FreeSpaceError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    try:
        setup = PlanningSetup.from_site(args.site, overrides)
        specs = [MethodSpec.parse(m.strip(), setup) for m in args.methods.split(",") if m.strip()]
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    methods = [sp.name for sp in specs]
    geom = hallway_geometry(setup.hallway)
    cases = []  # (scenario name, factory(seed) -> (people, start, waypoints, H, ids, time_limit))
    if args.pedestrians is not None:
        from sim.ped_replay import ReplayFileError, read_pedestrian_csv
        counts: dict = {}
        try:
            tracks = read_pedestrian_csv(args.pedestrians, counts)
        except ReplayFileError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        if any(counts.values()):
            print("replay warnings: " + ", ".join(f"{k} {v}" for k, v in counts.items() if v), file=sys.stderr)
        start = _floats(args.start, 3, "start") if args.start else np.array([1.5, 0.0, 0.0])
        wps = np.vstack([start[:2], _floats(args.goal, 2, "goal")]) if args.goal else np.vstack([start[:2], GOAL_1, GOAL_2])
        ids = sorted(tracks)

        def replay_case(seed, tracks=tracks, start=start, wps=wps, ids=ids):
            rep = PedestrianReplay(tracks, warnings=counts)
            return rep, start, wps, len(ids), ids, max(args.time_limit, 0.0)

        cases.append((args.pedestrians.stem, replay_case))
    else:
        for h in [x.strip() for x in args.humans.split(",") if x.strip()]:
            name = f"{h}p"
            try:
                scenario(name, 0)
            except ValueError as e:
                print(f"error: --humans {h}: {e}", file=sys.stderr)
                return 2

            def scen_case(seed, name=name):
                sc = scenario(name, seed)
                return sc.pedestrians(geom), sc.robot_start, sc.robot_waypoints, len(sc.starts), None, min(sc.time_limit_s, args.time_limit)

            cases.append((name, scen_case))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    prog = Progress(len(cases) * len(methods) * args.runs, "planner")
    rows, solve_all = [], {}
    for name, factory in cases:
        first = {}
        for spec in specs:
            m = spec.name
            metrics, solves, eps = [], [], []
            for r in range(args.runs):
                seed = args.seed + r
                people, start, wps, H, ids, tl = factory(seed)
                ep = run_episode(setup, spec, people, start, wps, seed=seed, time_limit=tl,
                                 plant_dt=args.plant_dt, n_humans=H, human_ids=ids)
                met = run_metrics(ep.t, ep.robot, ep.humans, setup.robot.length_m, setup.robot.width_m,
                                  setup.robot.human_radius_m, reached=ep.reached, wall_contact=ep.wall_contact)
                metrics.append(met)
                solves.append(ep.solve_ms)
                eps.append(ep)
                if r == 0:
                    first[m] = ep
                if args.out is not None:
                    stem = args.out / f"{name}_{m}_{r}"
                    np.savez_compressed(stem.with_suffix(".npz"), t=ep.t, robot=ep.robot, u=ep.u, humans=ep.humans,
                                        robot_length=setup.robot.length_m, robot_width=setup.robot.width_m,
                                        human_radius=setup.robot.human_radius_m)
                    d = met.as_dict()
                    d.update(reached=ep.reached, wall_contact=ep.wall_contact,
                             fallbacks=int(sum(s.startswith("fallback") for s in ep.status)),
                             recovery_steps=int(sum(s.startswith("recovery") for s in ep.status)))
                    Path(f"{stem}_metrics.json").write_text(json.dumps(json_safe(d), indent=2))
                prog.update(note=f"{name} {m} run {r}")
            sm = np.concatenate(solves) if solves else np.zeros(0)
            solve_all[(name, m)] = sm
            rows.append(_summary(name, m, metrics, sm, eps))
        if not args.no_plots and first:
            _plot_trajectories(args.json.with_name(f"{args.json.stem}_trajectories_{name.replace(':', '_')}.png"), name,
                               geom, first, setup.robot, factory(args.seed)[2])
    write_json("planner", rows, args.json)
    if not args.no_plots:
        _plot_compute(args.json.with_name(f"{args.json.stem}_compute.png"), solve_all)
    for row in rows:
        print(f"{row['scenario']:>6} {row['method']:>9}: success {row['successes']}/{row['runs']} "
              f"coll {row['collisions']} moving {row['moving_contacts']} avoidable {row['avoidable_contacts']} clear {row['clearance_mean_m']:.3f}+-{row['clearance_std_m']:.3f} m "
              f"time {row['time_mean_s']:.1f} s dist {row['distance_mean_m']:.2f} m "
              f"solve p50 {row['solve_ms_p50']:.2f} ms")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main(sys.argv[1:]))
