"""`sapcope bench planner`: the paper's planning table on the simulated hallway.

Closed loop in-process with a simulated clock (``bench.closed_loop``): planner at 1/T_s (10 Hz),
bed plant and pedestrians at a finer step (``--plant-dt``, default 0.02 s).

    sapcope bench planner --humans 2,4,6 --runs 10 --methods sfm,mpc_pf,proposed --json out.json

Who feeds the planners (``--input``, a comma list; every row says which fed it):
``truth`` (default) the true human states, the tracker not in the loop; ``perceived`` the central
layer's confirmed person tracks (``sim.perceived_people``): two simulated nodes detect the people
at 10 Hz with the node-level detection model (``sim.node_detections``: the edge node's measured
accuracy, misses, false detections, yaw flips; not the camera pipeline, see below), each frame is
delayed by ``--delay-ms`` (100) + N(0, ``--jitter-ms``^2) (20 % of the delay, as in the paper's
delay experiment), and the site's ``PerceptionLoop`` (the delay-aware tracker ``sapcope central``
runs: fusion, IMM tracking, out-of-order re-filtering, extrapolation to the plan time) gives the
planner its people and their position sd. ``perceived_edge``: the same, but the frames come from
the full simulated edge pipeline of the site's nodes (``sim.edge_frames.EdgeNodes``: virtual
cameras with the simulated detector, LiDAR, back-projection, pose MLE and yaw, as every edge node
in sim mode runs them; the nodes capture together at 10 Hz, each frame arrives after 30 ms of edge
processing plus the delay); it costs some 5-15 ms of CPU per node frame. The episode records and
scores the true people.

Protocol (``--protocol``): ``ours`` (default) drives every scenario to goal 2 at the site's
``mpc.v_ref`` (0.55 m/s), the table as before; ``paper`` as the paper ran it: 2p and 4p end at
goal 1 (12.75 m), 6p at goal 2 (21.5 m), at ``mpc.v_ref`` = ``PAPER_V_REF_M_S`` (0.7 m/s, the
bed's limit: the paper covers 12 m in 17.8 s, an average only a cruise at the limit gives).

    sapcope bench planner --humans 2,4,6 --runs 10 --input truth,perceived --protocol paper \
        --json docs/results/planner_paper.json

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

Rows (one per scenario x input x method): scenario, method, runs, successes (reached with no moving
contact), reached, collisions, contacts, moving_contacts, avoidable_contacts (sums over runs;
``central_layer.planning.metrics``), stopped_time_s (mean), safety_slowed / safety_brake
(filter interventions, sum), monitor_interventions (sum), clearance_mean_m, clearance_std_m
(of each run's minimum clearance), distance_*, time_* (travelled), intimate_time_s (mean per
run), solve_ms_p50/p99/max (planner compute time per step), input, protocol. Beside the JSON: ``<stem>_trajectories_<scenario>.png``
(first run of every method, like the paper's figures; ``..._<scenario>_perceived.png`` for the
perceived input) and ``<stem>_compute.png``
(violin plot of compute time per scenario and method). ``--out DIR`` writes every
run as ``DIR/<scenario>_<method>[_perceived]_<run>.npz``: t (T,), robot (T,3), u (T,4) applied
inputs, humans (T,H,3) [x, y, yaw] (NaN when absent), robot_length, robot_width,
human_radius; plus ``DIR/<scenario>_<method>_<run>_metrics.json`` with every metric.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from bench.closed_loop import DEFAULT_SITE, MethodSpec, PlanningSetup, parse_floats, run_episode, run_runs, summary
from bench.common import Progress, json_safe, write_json
from central_layer.perception_node import PerceptionLoop
from central_layer.planning.planner import METHODS
from schemas.config import load_site
from schemas.config.planning import RobotConfig
from schemas.geometry import footprint_corners_body, to_world
from sim.crowds import FreeSpaceError, free_space_override
from sim.edge_frames import EdgeNodes
from sim.hallway import draw_hallway, hallway_geometry
from sim.node_detections import jitter_s
from sim.ped_replay import PedestrianReplay, ReplayFileError, read_pedestrian_csv
from sim.perceived_people import PerceivedPeople
from sim.scenarios import GOAL_1, GOAL_2, scenario

# The loop lives in bench.closed_loop; these names stay importable from here.
__all__ = ["DEFAULT_SITE", "MethodSpec", "PlanningSetup", "main", "run_episode"]


def _plot_trajectories(path: Path, scen: str, geom, episodes: dict, robot: RobotConfig,
                       waypoints: np.ndarray | None = None) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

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


INPUTS = ("truth", "perceived", "perceived_edge")
PROTOCOLS = ("ours", "paper")
# The paper's protocol: the 2- and 4-person runs end at goal 1 (about 12 m from the start), the
# 6-person run at goal 2 (about 21 m): how many of the scenario's goals the bed drives to.
PAPER_GOALS = {"2p": 1, "4p": 1, "6p": 2}
# The paper's bed covers 12 m in 17.8 s, 0.67 m/s on average including its start and stop; with
# our reference profile (mpc.ref_accel 0.25 m/s^2 up from mpc.v_ref_min, down to the goal) that
# average needs a cruise at the bed's 0.7 m/s limit (robot.v_max): the speed a user who wants
# the paper's pace sets. [m/s]
PAPER_V_REF_M_S = 0.7
# Network delay of the perceived input by default: the middle of the paper's delay experiment
# (0-200 ms), with its jitter of 20 % of the delay. [ms]
DEFAULT_DELAY_MS = 100.0
# Offset of the perception's seed (node phases, detection noise, delays) from the run's seed,
# so it draws independently of the people and the plant of the same run.
PERCEPTION_SEED_OFFSET = 104729
# Offset of the edge nodes' seed (bodies, gait phases, camera and LiDAR noise) from the run's seed.
EDGE_SEED_OFFSET = 130363


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sapcope bench planner",
        description="Planning table of the paper: built-in hallway scenarios (2p, 4p, 6p) or a replayed "
        "pedestrian CSV, closed loop with the bed plant, methods sfm / mpc_pf / proposed.",
    )
    p.add_argument("--humans", default="2,4,6", help="built-in scenarios by participant count, e.g. 2,4,6")
    p.add_argument("--runs", type=int, default=10, help="runs (seeds) per scenario and method")
    p.add_argument("--methods", default="sfm,mpc_pf,proposed", help=f"comma list from {','.join(METHODS)}")
    p.add_argument("--input", default="truth", dest="inputs",
                   help="who feeds the planners, comma list: truth (the true people) and/or perceived "
                   "(the central layer's confirmed tracks of simulated node detections; sim.perceived_people) "
                   "and/or perceived_edge (the same, the nodes' frames from the full simulated edge pipeline)")
    p.add_argument("--protocol", choices=PROTOCOLS, default="ours",
                   help="ours: every scenario to goal 2 at the site's mpc.v_ref; paper: 2p/4p to goal 1, 6p to "
                   f"goal 2, at mpc.v_ref = {PAPER_V_REF_M_S} m/s (a --set mpc.v_ref=... still wins)")
    p.add_argument("--delay-ms", type=float, default=DEFAULT_DELAY_MS,
                   help="perceived input: network delay of every node frame [ms]")
    p.add_argument("--jitter-ms", type=float, default=None,
                   help="perceived input: sd of the delay's jitter [ms] (default 20 %% of the delay)")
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


class _UsageError(ValueError):
    """A bad combination of options (exit 2 with its message)."""


def _replay_case(args):
    """(name, case) of ``--pedestrians``: case(seed) -> (people, start, waypoints, H, ids, time limit)."""
    counts: dict = {}
    tracks = read_pedestrian_csv(args.pedestrians, counts)
    if any(counts.values()):
        print("replay warnings: " + ", ".join(f"{k} {v}" for k, v in counts.items() if v), file=sys.stderr)
    start = parse_floats(args.start, 3, "start") if args.start else np.array([1.5, 0.0, 0.0])
    wps = np.vstack([start[:2], parse_floats(args.goal, 2, "goal")]) if args.goal else np.vstack([start[:2], GOAL_1, GOAL_2])
    ids = sorted(tracks)

    def replay_case(seed, tracks=tracks, start=start, wps=wps, ids=ids):
        rep = PedestrianReplay(tracks, warnings=counts)
        return rep, start, wps, len(ids), ids, max(args.time_limit, 0.0)

    return args.pedestrians.stem, replay_case


def _scenario_cases(args, geom) -> list:
    """[(name, case)] of the built-in scenarios of ``--humans`` under ``--protocol``."""
    cases = []
    for h in [x.strip() for x in args.humans.split(",") if x.strip()]:
        name = f"{h}p"
        try:
            scenario(name, 0)
        except ValueError as e:
            raise _UsageError(f"--humans {h}: {e}") from None
        goals = PAPER_GOALS.get(name, 2) if args.protocol == "paper" else None

        def scen_case(seed, name=name, goals=goals):
            sc = scenario(name, seed)
            wps = sc.robot_waypoints if goals is None else sc.robot_waypoints[: goals + 1]
            return sc.pedestrians(geom), sc.robot_start, wps, len(sc.starts), None, min(sc.time_limit_s, args.time_limit)

        cases.append((name, scen_case))
    return cases


def _perceived(case, site, delay_ms: float, jitter_ms: float | None, edge: bool):
    """The case with its people seen through the site's central-layer perception (sim.perceived_people),
    fed by the node-level detection model or, with ``edge``, by the site's nodes' full edge pipeline."""
    def perceived_case(seed):
        people, start, wps, H, ids, tl = case(seed)
        nodes = (EdgeNodes(site, people.ids.size, np.random.default_rng(seed + EDGE_SEED_OFFSET))
                 if edge else None)
        seen = PerceivedPeople(people, PerceptionLoop(site, "delay_aware"), delay_s=delay_ms / 1000.0,
                               jitter_s=jitter_s(delay_ms, jitter_ms=jitter_ms), seed=seed + PERCEPTION_SEED_OFFSET,
                               edge=nodes)
        return seen, start, wps, H, ids, tl

    return perceived_case


def _configure(args):
    """(setup, specs, inputs, site or None) of the options; _UsageError / ValueError / OSError on bad ones."""
    inputs = [x.strip() for x in args.inputs.split(",") if x.strip()]
    bad = [x for x in inputs if x not in INPUTS]
    if bad or not inputs:
        raise _UsageError(f"--input {args.inputs!r}: choose one or more of {', '.join(INPUTS)}")
    for flag, value in (("--delay-ms", args.delay_ms), ("--jitter-ms", args.jitter_ms)):
        if value is not None and not (math.isfinite(value) and value >= 0.0):
            raise _UsageError(f"{flag} {value!r}: a network delay is a finite number of ms >= 0")
    if any(x != "truth" for x in inputs) and args.pedestrians is not None:
        raise _UsageError("--input perceived/perceived_edge needs the built-in hallway's nodes: not with --pedestrians")
    overrides = ([f"mpc.v_ref={PAPER_V_REF_M_S}"] if args.protocol == "paper" else []) + list(args.overrides)
    if args.free_space:
        try:
            overrides.append(free_space_override(args.free_space))
        except FreeSpaceError as e:
            raise _UsageError(str(e)) from None
    setup = PlanningSetup.from_site(args.site, overrides)
    specs = [MethodSpec.parse(m.strip(), setup) for m in args.methods.split(",") if m.strip()]
    site = load_site(args.site, overrides) if any(x != "truth" for x in inputs) else None
    return setup, specs, inputs, site


def _save_run(out: Path, stem: str, setup: PlanningSetup, ep, met) -> None:
    """``out/<stem>.npz`` (trajectories) and ``out/<stem>_metrics.json`` of one run."""
    path = out / stem
    np.savez_compressed(path.with_suffix(".npz"), t=ep.t, robot=ep.robot, u=ep.u, humans=ep.humans,
                        robot_length=setup.robot.length_m, robot_width=setup.robot.width_m,
                        human_radius=setup.robot.human_radius_m)
    d = met.as_dict()
    d.update(reached=ep.reached, wall_contact=ep.wall_contact,
             fallbacks=int(sum(s.startswith("fallback") for s in ep.status)),
             recovery_steps=int(sum(s.startswith("recovery") for s in ep.status)))
    Path(f"{path}_metrics.json").write_text(json.dumps(json_safe(d), indent=2))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.runs < 1:
        print("error: --runs must be >= 1", file=sys.stderr)
        return 2
    try:
        setup, specs, inputs, site = _configure(args)
        geom = hallway_geometry(setup.hallway)
        cases = [_replay_case(args)] if args.pedestrians is not None else _scenario_cases(args, geom)
    except (ValueError, OSError, ReplayFileError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
    prog = Progress(len(cases) * len(inputs) * len(specs) * args.runs, "planner")
    rows, solve_all = [], {}
    for name, base_case in cases:
        for inp in inputs:
            case = (base_case if inp == "truth" else
                    _perceived(base_case, site, args.delay_ms, args.jitter_ms, edge=inp == "perceived_edge"))
            tag = "" if inp == "truth" else f"_{inp}"
            first = {}
            for spec in specs:
                m = spec.name

                def on_run(r, ep, met, m=m):
                    if args.out is not None:
                        _save_run(args.out, f"{name}_{m}{tag}_{r}", setup, ep, met)
                    prog.update(note=f"{name} {m} {inp} run {r}")

                metrics, eps = run_runs(setup, spec, case, args.runs, seed=args.seed, plant_dt=args.plant_dt,
                                        on_run=on_run)
                first[m] = eps[0]
                sm = np.concatenate([e.solve_ms for e in eps])
                solve_all[(name, m + tag.replace("_", "/"))] = sm
                rows.append({**summary(name, m, metrics, sm, eps), "input": inp, "protocol": args.protocol})
            if not args.no_plots and first:
                _plot_trajectories(args.json.with_name(f"{args.json.stem}_trajectories_{name.replace(':', '_')}{tag}.png"),
                                   f"{name}{' ' + inp if tag else ''}", geom, first, setup.robot, base_case(args.seed)[2])
    write_json("planner", rows, args.json)
    if not args.no_plots:
        _plot_compute(args.json.with_name(f"{args.json.stem}_compute.png"), solve_all)
    for row in rows:
        print(f"{row['scenario']:>6} {row['method']:>9} {row['input']:>14}: success {row['successes']}/{row['runs']} "
              f"coll {row['collisions']} moving {row['moving_contacts']} avoidable {row['avoidable_contacts']} clear {row['clearance_mean_m']:.3f}+-{row['clearance_std_m']:.3f} m "
              f"time {row['time_mean_s']:.1f} s dist {row['distance_mean_m']:.2f} m "
              f"solve p50 {row['solve_ms_p50']:.2f} ms")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main(sys.argv[1:]))
