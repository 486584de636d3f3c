"""`sapcope bench crowd`: the planner among people who do not yield.

Windows of a recorded crowd (default: the repository's copy of the ETH "eth" crowd,
sim/data/crowds/eth.csv, its free space and a bed crossing the main flow), or blind replays of
the simulator's social-force walkers (recorded with no bed, then replayed: they walk through the
bed), closed loop as ``sapcope bench planner`` (same loop, ``bench.closed_loop``, plant, metrics and method variants):

    sapcope bench crowd --windows 12 --json docs/results/crowd_eth.json
    sapcope bench crowd --blind-sim 6p --windows 10 --json docs/results/crowd_blind6p.json
    sapcope bench crowd --pedestrians my.csv --free-space 0,0,20,10 --start 1,5,0 --goal 19,5 --json out.json

ETH windows: ``--window-s`` long (45 s), starts on a 5 s grid, the busiest first, overlapping by at
most a third, with at least ``--min-people`` (5) people in view on average; the run's time limit
is the window. Blind replays: seeds 0..N-1 of the scenario, 90 s.

Rows: one per window and method (``kind`` "window": window, t0_s, people_mean, method, reached,
success, contacts, moving_contacts, avoidable_contacts, stopped_time_s, clearance_m,
intimate_time_s, distance_m, time_s, safety_slowed, safety_brake, monitor_interventions,
solve_ms_p50), then one summary per method (``kind`` "summary": windows, reached, successes, sums of
the contacts, reached_frac, mean stopped time, min clearance). Beside the JSON:
``<stem>_worst_<method>.png``, the worst window of each method (bed footprints, people, contacts:
red = avoidable, orange = moving, grey = the bed standing).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bench.closed_loop import DEFAULT_SITE, MethodSpec, PlanningSetup, episode_metrics, parse_floats, run_episode
from bench.common import Progress, write_json
from central_layer.planning.metrics import clearance_series, contact_events
from sim.crowds import (
    ETH_CSV,
    ETH_FREE_SPACE,
    ETH_GOAL,
    ETH_START,
    FreeSpaceError,
    blind_walkers,
    crowd_windows,
    free_space_override,
)
from sim.ped_replay import PedestrianReplay, ReplayFileError, _dt_rec, read_pedestrian_csv, tracks_window

DEFAULT_METHODS = "proposed,proposed:nofilter,proposed:nofilter:monitor,mpc_pf,sfm"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sapcope bench crowd", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--pedestrians", type=Path, default=None,
                     help=f"CSV t,id,x,y of a recorded crowd (default {ETH_CSV.relative_to(ETH_CSV.parents[3])})")
    src.add_argument("--blind-sim", metavar="SCENARIO", help="blind replays of a built-in scenario's walkers (2p/4p/6p)")
    p.add_argument("--windows", type=int, default=12, help="number of windows (or blind-sim seeds)")
    p.add_argument("--window-s", type=float, default=45.0, help="window length [s] (recorded crowd)")
    p.add_argument("--min-people", type=float, default=5.0, help="least mean number of people in view per window")
    p.add_argument("--free-space", metavar="X0,Y0,X1,Y1[;...]", help="free-space rectangles (default: ETH's for the "
                   "ETH file, the site's hallway otherwise)")
    p.add_argument("--start", help="bed start X,Y,YAW (default: ETH crossing / the hallway's start)")
    p.add_argument("--goal", help="bed goal X,Y (default: ETH crossing / goal 1 then goal 2 of the hallway)")
    p.add_argument("--methods", default=DEFAULT_METHODS, help="comma list of methods with variants (bench planner)")
    p.add_argument("--json", required=True, type=Path, help="output JSON path")
    p.add_argument("--site", type=Path, default=DEFAULT_SITE, help="site config (default deploy/site.toml)")
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE", help="config override")
    p.add_argument("--time-limit", type=float, default=None, help="run time limit [s] (default: the window / 90 s)")
    p.add_argument("--plant-dt", type=float, default=0.02, help="plant and pedestrian step [s]")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    return p


def _windows(args, setup_hallway):
    """[(name, tracks, t0, people_mean, warnings)], start (3,), waypoints (W, 2), time limit, free space text."""
    from sim.scenarios import GOAL_1, GOAL_2, ROBOT_START

    if args.blind_sim:
        from sim.scenarios import scenario

        sc = scenario(args.blind_sim, 0)
        tl = args.time_limit or sc.time_limit_s
        out = []
        for seed in range(args.windows):
            tr = blind_walkers(args.blind_sim, seed, tl, hallway=setup_hallway)
            mean = float(np.mean([sum(1 for v in tr.values() if v[0, 0] <= t <= v[-1, 0]) for t in np.arange(0, tl, 1.0)]))
            out.append((f"{args.blind_sim}_blind_s{seed}", tr, 0.0, mean, {}))
        start = parse_floats(args.start, 3, "start") if args.start else ROBOT_START.copy()
        wps = np.vstack([start[:2], parse_floats(args.goal, 2, "goal")]) if args.goal else np.vstack([start[:2], GOAL_1, GOAL_2])
        return out, start, wps, tl, args.free_space
    path = args.pedestrians or ETH_CSV
    eth = path.resolve() == ETH_CSV.resolve()
    counts: dict = {}
    tracks = read_pedestrian_csv(path, counts)
    dt = _dt_rec(tracks)
    wins = crowd_windows(tracks, args.windows, args.window_s, dt_rec=dt, min_people=args.min_people)
    out = []
    for t0, mean in wins:
        w = tracks_window(tracks, t0, t0 + args.window_s)
        out.append((f"{path.stem}_t{t0:.0f}", w, t0, mean, counts))
    default_start = ETH_START if eth else ROBOT_START
    start = parse_floats(args.start, 3, "start") if args.start else default_start.copy()
    if args.goal:
        wps = np.vstack([start[:2], parse_floats(args.goal, 2, "goal")])
    else:
        wps = np.vstack([start[:2], ETH_GOAL]) if eth else np.vstack([start[:2], GOAL_1, GOAL_2])
    return out, start, wps, args.time_limit or args.window_s, args.free_space or (ETH_FREE_SPACE if eth else None)


def _badness(row: dict) -> tuple:
    return (row["avoidable_contacts"], row["moving_contacts"], not row["reached"], row["contacts"],
            -(row["clearance_m"] if row["clearance_m"] is not None and np.isfinite(row["clearance_m"]) else 1e9))


def _plot_worst(path: Path, title: str, geom, ep, robot, wps) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from schemas.geometry import footprint_corners_body, to_world
    from sim.hallway import draw_hallway

    fig, ax = plt.subplots(figsize=(8, 7))
    draw_hallway(ax, geom)
    for h in range(ep.humans.shape[1]):
        xy = ep.humans[:, h, :2]
        ok = np.isfinite(xy).all(1)
        if ok.any():
            ax.plot(xy[ok, 0], xy[ok, 1], "-", lw=0.7, color="0.55", alpha=0.8)
    ax.plot(ep.robot[:, 0], ep.robot[:, 1], "k-", lw=2, label="bed (CG)")
    corners = footprint_corners_body(robot.length_m, robot.width_m)
    for i in range(0, len(ep.t), max(len(ep.t) // 15, 1)):
        ax.add_patch(Polygon(to_world(ep.robot[i], corners), closed=True, fill=False, edgecolor="k", alpha=0.35, lw=0.8))
    clear = clearance_series(ep.robot, ep.humans, robot.length_m, robot.width_m, robot.human_radius_m)
    labels = set()
    for e in contact_events(ep.t, ep.robot, clear):
        color, lab = ("red", "avoidable contact") if e.avoidable else (("orange", "moving contact") if e.moving
                                                                        else ("0.4", "contact, bed standing"))
        ax.add_patch(Polygon(to_world(ep.robot[e.index], corners), closed=True, fill=False, edgecolor=color, lw=1.5))
        ax.plot(*ep.humans[e.index, e.human, :2], "x", color=color, ms=10, mew=2.5,
                label=None if lab in labels else lab)
        labels.add(lab)
    ax.plot(*np.asarray(wps)[-1], "k*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlim(geom.rects[:, 0].min() - 0.5, geom.rects[:, 1].max() + 0.5)
    ax.set_ylim(geom.rects[:, 2].min() - 0.5, geom.rects[:, 3].max() + 0.5)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.windows < 1:
        print("error: --windows must be >= 1", file=sys.stderr)
        return 2
    try:
        base = PlanningSetup.from_site(args.site, list(args.overrides))
        wins, start, wps, tl, fs = _windows(args, base.hallway)
        overrides = list(args.overrides) + ([free_space_override(fs)] if fs else [])
        setup = PlanningSetup.from_site(args.site, overrides)
        specs = [MethodSpec.parse(m.strip(), setup) for m in args.methods.split(",") if m.strip()]
    except (ValueError, OSError, ReplayFileError, FreeSpaceError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not wins:
        print(f"error: no window of {args.window_s:g} s with >= {args.min_people:g} people in view", file=sys.stderr)
        return 2
    from sim.hallway import hallway_geometry

    geom = hallway_geometry(setup.hallway)
    print(f"crowd: {len(wins)} windows: " + ", ".join(f"{n} ({m:.1f} people)" for n, _, _, m, _ in wins), file=sys.stderr)
    prog = Progress(len(wins) * len(specs), "crowd")
    rows, worst = [], {}
    rb = setup.robot
    for name, tracks, t0, mean, warn in wins:
        for spec in specs:
            rep = PedestrianReplay(tracks, t0=0.0)
            ids = list(rep.ids)
            ep = run_episode(setup, spec, rep, start, wps, seed=0, time_limit=tl, plant_dt=args.plant_dt,
                             human_ids=ids)
            met = episode_metrics(setup, ep)
            row = {"kind": "window", "window": name, "t0_s": t0, "people_mean": mean, "method": spec.name,
                   "reached": met.reached, "success": met.success, "contacts": met.contacts,
                   "moving_contacts": met.moving_contacts, "avoidable_contacts": met.avoidable_contacts,
                   "stopped_time_s": met.stopped_time_s, "clearance_m": met.clearance_m,
                   "intimate_time_s": met.intimate_time_s, "distance_m": met.distance_m, "time_s": met.time_s,
                   "wall_contact": ep.wall_contact,
                   "safety_slowed": (ep.safety or {}).get("slowed", 0), "safety_brake": (ep.safety or {}).get("brake", 0),
                   "monitor_interventions": int(sum((ep.monitor or {}).values())),
                   "solve_ms_p50": float(np.percentile(ep.solve_ms, 50)) if ep.solve_ms.size else None,
                   "replay_warnings": {k: v for k, v in rep.warnings.items() if v}}
            rows.append(row)
            if spec.name not in worst or _badness(row) > _badness(worst[spec.name][0]):
                worst[spec.name] = (row, ep)
            prog.update(note=f"{name} {spec.name}: reached {met.reached} moving {met.moving_contacts} "
                        f"avoidable {met.avoidable_contacts}")
    for spec in specs:
        rs = [r for r in rows if r["method"] == spec.name]
        cl = np.array([r["clearance_m"] for r in rs], float)
        rows.append({"kind": "summary", "method": spec.name, "windows": len(rs),
                     "reached": int(sum(r["reached"] for r in rs)), "successes": int(sum(r["success"] for r in rs)),
                     "reached_frac": float(np.mean([r["reached"] for r in rs])),
                     "contacts": int(sum(r["contacts"] for r in rs)),
                     "moving_contacts": int(sum(r["moving_contacts"] for r in rs)),
                     "avoidable_contacts": int(sum(r["avoidable_contacts"] for r in rs)),
                     "stopped_time_s": float(np.mean([r["stopped_time_s"] for r in rs])),
                     "clearance_min_m": float(cl[np.isfinite(cl)].min()) if np.isfinite(cl).any() else None,
                     "time_mean_s": float(np.mean([r["time_s"] for r in rs])),
                     "safety_slowed": int(sum(r["safety_slowed"] for r in rs)),
                     "safety_brake": int(sum(r["safety_brake"] for r in rs)),
                     "monitor_interventions": int(sum(r["monitor_interventions"] for r in rs))})
    write_json("crowd", rows, args.json)
    if not args.no_plots:
        for m, (row, ep) in worst.items():
            _plot_worst(args.json.with_name(f"{args.json.stem}_worst_{m.replace(':', '_')}.png"),
                        f"{row['window']} {m}: reached {row['reached']}, contacts {row['contacts']}, moving "
                        f"{row['moving_contacts']}, avoidable {row['avoidable_contacts']}", geom, ep, rb, wps)
    for r in rows:
        if r["kind"] == "summary":
            print(f"{r['method']:>28}: reached {r['reached']}/{r['windows']} success {r['successes']} contacts "
                  f"{r['contacts']} moving {r['moving_contacts']} avoidable {r['avoidable_contacts']} stopped "
                  f"{r['stopped_time_s']:.1f} s clear_min {r['clearance_min_m']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main(sys.argv[1:]))
