"""`sapcope demo`: the whole distributed system on one machine.

Launches, as separate OS processes over Zenoh on loopback: a router, the bed
bridge, two edge nodes, the central layer and the simulated world (plus, with
``--delay-ms``, a userspace TCP delay proxy between each edge node and the
router). It waits until every process is alive (liveliness tokens), starts
the world, shows progress, ends when the world says the scenario is over or
at ``--timeout``, shuts every process down (SIGTERM, then SIGKILL; no process
is left behind), and writes a run folder:

    DIR/metrics.json     completed, collisions, contacts, moving_contacts, avoidable_contacts,
                         reached, success, stopped_time_s, clearance_min_m, time_s, distance_m,
                         latency_ms_p50/p99 (capture -> command at the bridge),
                         rejected messages per process, and the other planning metrics;
                         safety: the bridge's separation-monitor interventions by reason
                         and the time the bed crept for lack of coverage (from the last
                         Health reports, so up to 1 s short)
    DIR/trajectory.png   the bed's path and the people's, over the hallway
    DIR/logs/<process>.log
    DIR/bus.mcap         with --record: every bus message and the Foxglove channels (`sapcope record`)

``--kill edge-isn1@10`` injects a fault: that process is SIGKILLed at 10 s of
world time and the run goes on without it (metrics.json records it under
``killed``; with an edge node lost, ``coverage_creep_s`` says how long the bed
crept because its path ran through space no live node saw).

Exit status 0 when the scenario completed with no moving contact (no contact while the bed
moved; people walking into a standing bed, as replayed people do, are counted in ``contacts``),
1 otherwise.

    sapcope demo --scenario 6p
    sapcope demo --pedestrians sim/data/crowds/blind_6p_s0.csv    # replayed people who do not yield
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from schemas.config import SiteConfig, load_site
from sapcope.launcher import ProcessFailed
from sapcope.system import LocalSystem, Recording

log = logging.getLogger(__name__)
DEFAULT_SITE = Path(__file__).resolve().parents[1] / "deploy" / "site.toml"


def _plot(path: Path, site: SiteConfig, t: np.ndarray, robot: np.ndarray, humans: np.ndarray,
          size: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(8, 6))
    for seg in site.hallway.segments:
        ax.add_patch(Rectangle((seg.x_min, seg.y_min), seg.x_max - seg.x_min, seg.y_max - seg.y_min,
                               facecolor="0.93", edgecolor="none"))
    for j in range(humans.shape[1]):
        ax.plot(humans[:, j, 0], humans[:, j, 1], "-", lw=1, alpha=0.8, label="people" if j == 0 else None)
    ax.plot(robot[:, 0], robot[:, 1], "k-", lw=2, label="bed (CG)")
    length, width = (float(size[0]), float(size[1])) if size is not None else (2.6, 1.0)
    for k in np.linspace(0, len(robot) - 1, 8).astype(int) if len(robot) else []:
        x, y, psi = robot[k]
        corner = np.array([x, y]) + np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]]) @ [-length / 2, -width / 2]
        ax.add_patch(Rectangle(tuple(corner), length, width, angle=math.degrees(psi), fill=False, ec="k", lw=0.8))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _metrics(rec: Recording, site: SiteConfig, launcher_codes: dict, wall_s: float) -> dict:
    from central_layer.planning.metrics import run_metrics

    t, robot, humans = rec.arrays(rec.world_start_s())
    world = next((h for name, h in rec.health.items() if name.startswith("sim/")), None)
    reached = bool(world and world.detail.get("goal_reached") == "true")
    size = rec.robot_size if rec.robot_size is not None else np.array([site.robot.length_m, site.robot.width_m])
    run = run_metrics(t, robot, humans, float(size[0]), float(size[1]), site.robot.human_radius_m,
                      reached=reached) if len(t) > 1 else None
    bridge = rec.health.get(f"bridge/{site.bridge.robot_id}")

    def latency(key: str) -> float | None:
        value = bridge.detail.get(key) if bridge else None
        try:
            return float(value) if value is not None else None
        except ValueError:
            return None

    metrics = {
        "completed": reached,
        "collisions": run.collisions if run else None,
        # passive safety (central_layer.planning.metrics): contacts, those while the bed moved, those
        # with a person in view >= 2 s before; success = reached with no moving contact
        "contacts": run.contacts if run else None,
        "moving_contacts": run.moving_contacts if run else None,
        "avoidable_contacts": run.avoidable_contacts if run else None,
        "reached": reached,
        "success": run.success if run else False,
        "stopped_time_s": run.stopped_time_s if run else None,
        "clearance_min_m": run.clearance_m if run else None,
        "time_s": run.time_s if run else None,
        "distance_m": run.distance_m if run else None,
        "latency_ms_p50": latency("latency_ms_p50"),
        "latency_ms_p99": latency("latency_ms_p99"),
        "latency_samples": latency("latency_n"),
        "rejected": {name: dict(h.rejected) for name, h in sorted(rec.health.items())},
        "exit_codes": launcher_codes,
        "wall_time_s": wall_s,
    }
    metrics.update(_safety_metrics(rec, site))
    if run:
        extra = run.as_dict()
        for k in ("success", "collisions", "clearance_m", "distance_m", "time_s", "contacts", "moving_contacts",
                  "avoidable_contacts", "reached", "stopped_time_s"):
            extra.pop(k)
        metrics["planning"] = extra
    return metrics


def _safety_metrics(rec: Recording, site: SiteConfig) -> dict:
    """The bridge's separation-monitor interventions (control cycles in which it lowered the
    speed, by reason) and how long the central layer capped the bed to creep speed because
    its path ran through space no live edge node saw, from the last Health reports."""
    bridge = rec.health.get(f"bridge/{site.bridge.robot_id}")
    central = rec.health.get("central/cl")
    interventions = {k[len("separation_"):]: int(v) for k, v in (bridge.counters if bridge else {}).items()
                     if k.startswith("separation_")}
    creep_ms = central.counters.get("coverage_creep_ms") if central else None
    return {
        "separation_interventions": interventions if bridge else None,
        "separation_intervention_cycles": sum(interventions.values()) if bridge else None,
        "coverage_creep_s": creep_ms / 1000.0 if creep_ms is not None else None,
        "coverage_creep_plans": central.counters.get("coverage_creep_plans") if central else None,
    }


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="sapcope demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", default=str(DEFAULT_SITE), metavar="FILE", help="site TOML (default: deploy/site.toml)")
    parser.add_argument("--scenario", default=None, help="2p, 4p, 6p or a pedestrian CSV (default: the site's [sim] scenario)")
    parser.add_argument("--pedestrians", default=None, metavar="CSV",
                        help="replay recorded people (t,id,x,y; they do not yield) in the world instead of the "
                        "scenario's walkers, e.g. sim/data/crowds/blind_6p_s0.csv")
    parser.add_argument("--free-space", default=None, metavar="X0,Y0,X1,Y1[;...]",
                        help="free-space rectangles for every process (replaces the site's [hallway])")
    parser.add_argument("--delay-ms", type=float, default=0.0, help="latency added on every edge-node link")
    parser.add_argument("--jitter-ms", type=float, default=0.0, help="jitter added on every edge-node link")
    parser.add_argument("--timeout", type=float, default=180.0, help="give up after this many seconds of world time")
    parser.add_argument("--out", default="runs/demo", metavar="DIR", help="run folder (default runs/demo)")
    parser.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                        help="config override passed to every process")
    parser.add_argument("--record", action="store_true",
                        help="also run `sapcope record`: every bus message into DIR/bus.mcap (MCAP, for Foxglove/replay)")
    parser.add_argument("--seed", type=int, default=None,
                        help="scenario seed (shorthand for --set sim.seed=N; default: the site's [sim] seed)")
    parser.add_argument("--kill", action="append", default=[], metavar="PROCESS@SECONDS",
                        help="fault injection: SIGKILL a process (edge-<node>, central, bridge) at this world time")
    args = parser.parse_args(argv)
    kills: dict[str, float] = {}
    for item in args.kill:
        name, _, when = item.rpartition("@")
        try:
            kills[name] = float(when)
        except ValueError:
            parser.error(f"--kill {item!r}: expected PROCESS@SECONDS, e.g. edge-isn1@10")
    if args.seed is not None:
        args.overrides.append(f"sim.seed={args.seed}")
    if args.free_space:
        from sim.crowds import FreeSpaceError, free_space_override
        try:
            args.overrides.append(free_space_override(args.free_space))
        except FreeSpaceError as exc:
            parser.error(str(exc))
    extra = {}
    if args.pedestrians:
        csv = Path(args.pedestrians).resolve()
        if not csv.is_file():
            parser.error(f"--pedestrians {args.pedestrians}: no such file")
        extra["sim"] = ["--pedestrians", str(csv)]
    if args.delay_ms < 0 or args.jitter_ms < 0 or args.timeout <= 0:
        parser.error("--delay-ms and --jitter-ms must be >= 0 and --timeout > 0")
    site_path = Path(args.site).resolve()
    site = load_site(site_path, args.overrides)
    scenario = args.scenario or site.sim.scenario
    if args.pedestrians:
        scenario = f"{Path(args.pedestrians).stem} (replay; bed route of {scenario})"
    out = Path(args.out)
    if (out / "logs").exists():
        shutil.rmtree(out / "logs")
    out.mkdir(parents=True, exist_ok=True)

    failure: str | None = None
    interrupted: int | None = None  # the exit code of a SIGINT/SIGTERM/SIGHUP: metrics.json is still written
    started = time.monotonic()
    print(f"demo: scenario {scenario}, {len(site.nodes)} edge nodes"
          + (f", edge links delayed {args.delay_ms:g} +- {args.jitter_ms:g} ms" if args.delay_ms or args.jitter_ms else ""),
          flush=True)
    system = LocalSystem(site_path, scenario=args.scenario or site.sim.scenario, run_dir=out, delay_ms=args.delay_ms,
                         jitter_ms=args.jitter_ms, overrides=args.overrides, extra_args=extra,
                         record=(out / "bus.mcap").resolve() if args.record else None)
    rec = system.rec
    bad = sorted(set(kills) - (set(system.specs) - {"router", "sim"}))
    if bad:
        parser.error(f"--kill: unknown process {', '.join(bad)}; choose from "
                     f"{', '.join(sorted(set(system.specs) - {'router', 'sim'}))}")
    killed: dict[str, float] = {}
    with system:
        try:
            print(f"demo: starting {len(system.specs)} processes (router {system.router_endpoint}) ...", flush=True)
            system.start()
            print("demo: all processes alive; the world is running", flush=True)
            last_print = 0.0
            while not system.world_done():
                system.poll()
                now = time.monotonic()
                if rec.t and now - last_print >= 1.0:
                    last_print = now
                    x, y, psi = rec.robot[-1]
                    mode = rec.states[-1][1].mode if rec.states else "?"
                    print(f"demo: t={system.world_time():6.1f}s bed ({x:5.2f}, {y:5.2f}, {math.degrees(psi):6.1f} deg) "
                          f"mode {mode:<8} people {len(rec.people[-1])}", flush=True)
                for name, when in kills.items():
                    if name not in killed and rec.t and system.world_time() >= when:
                        system.kill(name)
                        killed[name] = system.world_time()
                        print(f"demo: killed {name} at t={killed[name]:.1f}s", flush=True)
                if system.world_time() > args.timeout:
                    failure = f"timeout after {args.timeout:.0f} s of world time"
                    break
                time.sleep(0.05)
            system.run_for(0.5, until_done=False)  # the last health reports
        except ProcessFailed as exc:
            failure = str(exc)
        except KeyboardInterrupt:
            failure, interrupted = "interrupted", 130
        except SystemExit as exc:  # the launcher's SIGTERM/SIGHUP handler (it stopped the processes)
            failure, interrupted = "interrupted", int(exc.code) if isinstance(exc.code, int) else 1
        finally:
            codes = system.close()
    left = [name for name, pid in system.launcher.pids().items() if _exists(pid)]
    metrics = _metrics(rec, site, codes, time.monotonic() - started)
    metrics["scenario"] = scenario
    metrics["seed"] = site.sim.seed
    metrics["delay_ms"], metrics["jitter_ms"] = args.delay_ms, args.jitter_ms
    metrics["failure"] = failure
    metrics["interrupted"] = interrupted is not None
    metrics["killed"] = killed
    metrics["recording"] = str(out / "bus.mcap") if args.record else None
    metrics["processes_left_behind"] = left
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str) + "\n")
    if rec.t:
        t, robot, humans = rec.arrays(rec.world_start_s())
        _plot(out / "trajectory.png", site, t, robot, humans, rec.robot_size,
              f"demo {scenario}: {'completed' if metrics['completed'] else 'not completed'}, "
              f"clearance {metrics['clearance_min_m'] or float('nan'):.2f} m")
    print(json.dumps({k: v for k, v in metrics.items() if k not in ("planning", "exit_codes")}, indent=2, default=str))
    print(f"demo: run folder {out}/ (metrics.json, trajectory.png, logs/{', bus.mcap' if args.record else ''})")
    if failure:
        print(f"demo: FAILED: {failure}", file=sys.stderr)
    if interrupted is not None:
        return interrupted
    ok = metrics["completed"] and metrics["moving_contacts"] == 0 and not left and not failure
    return 0 if ok else 1
