"""`sapcope bench pareto`: clearance against travel time as the field weight varies.

One pair of weights says little about two fields; the honest comparison of the proposed
planner (asymmetric personal-space field, `mpc.ps_weight`) with MPC+PF (symmetric
potential field, `baselines.pf.weight`) is each planner's clearance against its travel
time over a range of its field weight. For every scenario, method and weight factor f,
`--runs` closed-loop runs of `bench.closed_loop.run_runs` (the planner bench's own loop,
true human states, the site's configuration with only that weight scaled by f):

    sapcope bench pareto --humans 4,6 --runs 10 --factors 0.25,0.5,1,2,4 --json docs/results/pareto.json

Rows: {"scenario", "method", "factor", "weight", "runs", "successes", "collisions",
"clearance_mean_m", "clearance_std_m", "intimate_time_s", "time_mean_s", "time_std_s",
"distance_mean_m", ...} (`bench.planner`'s summary plus factor and weight); beside the JSON
`<stem>.png`: clearance against travel time, one curve per method, one panel per scenario.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.common import Progress, write_json
from bench.closed_loop import DEFAULT_SITE, PlanningSetup, run_runs, summary
from sim.hallway import hallway_geometry
from sim.scenarios import scenario

METHODS = ("proposed", "mpc_pf")


def weighted(setup: PlanningSetup, method: str, factor: float) -> tuple[PlanningSetup, float]:
    """The setup with the method's field weight scaled by factor (everything else, the safety filter
    included, as the site says), and that weight."""
    if method == "proposed":
        w = setup.mpc.ps_weight * factor
        return replace(setup, mpc=setup.mpc.model_copy(update={"ps_weight": w})), w
    w = setup.baselines.pf.weight * factor
    pf = setup.baselines.pf.model_copy(update={"weight": w})
    return replace(setup, baselines=setup.baselines.model_copy(update={"pf": pf})), w


def sweep(setup: PlanningSetup, scenarios: list[str], factors: list[float], runs: int, seed: int = 0,
          plant_dt: float = 0.02) -> list[dict]:
    geom = hallway_geometry(setup.hallway)
    rows = []
    with Progress(len(scenarios) * len(METHODS) * len(factors) * runs, "pareto") as bar:
        for name in scenarios:
            for m in METHODS:
                for f in factors:
                    s, w = weighted(setup, m, f)
                    def case(sd, name=name):
                        sc = scenario(name, sd)
                        return sc.pedestrians(geom), sc.robot_start, sc.robot_waypoints, len(sc.starts), None, sc.time_limit_s

                    def on_run(r, ep, met, name=name, m=m, f=f):
                        bar.update(note=f"{name} {m} x{f:g} run {r}")

                    metrics, eps = run_runs(s, m, case, runs, seed=seed, plant_dt=plant_dt, on_run=on_run)
                    row = summary(name, m, metrics, np.concatenate([e.solve_ms for e in eps]))
                    rows.append({"scenario": name, "method": m, "factor": float(f), "weight": float(w),
                                 **{k: v for k, v in row.items() if k not in ("scenario", "method")}})
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scen = list(dict.fromkeys(r["scenario"] for r in rows))
    fig, axes = plt.subplots(1, len(scen), figsize=(5 * len(scen), 4), squeeze=False)
    for ax, name in zip(axes[0], scen):
        for m, style in (("proposed", "o-"), ("mpc_pf", "s--")):
            sel = sorted((r for r in rows if r["scenario"] == name and r["method"] == m), key=lambda r: r["factor"])
            ax.plot([r["time_mean_s"] for r in sel], [r["clearance_mean_m"] for r in sel], style, label=m)
            for r in sel:
                ax.annotate(f"x{r['factor']:g}", (r["time_mean_s"], r["clearance_mean_m"]), fontsize=7)
        ax.set_title(f"{name}: clearance vs travel time over the field weight")
        ax.set_xlabel("travel time [s]")
        ax.set_ylabel("mean minimum clearance [m]")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="sapcope bench pareto", description=__doc__.split("\n\n")[0])
    ap.add_argument("--humans", default="4,6", help="built-in scenarios (people), comma separated")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--factors", default="0.25,0.5,1,2,4", help="field weight factors, comma separated")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--site", type=Path, default=DEFAULT_SITE)
    ap.add_argument("--json", type=Path, required=True)
    a = ap.parse_args(argv)
    try:
        factors = [float(x) for x in a.factors.split(",") if x.strip()]
        if not factors or any(not (f > 0) for f in factors):
            raise ValueError(f"--factors must be positive numbers, got {a.factors!r}")
        if a.runs < 1:
            raise ValueError("--runs must be >= 1")
        scen = [f"{h.strip()}p" for h in a.humans.split(",") if h.strip()]
        for s in scen:
            scenario(s, 0)
        setup = PlanningSetup.from_site(a.site)
    except (ValueError, OSError) as e:
        print(f"bench pareto: {e}", file=sys.stderr)
        return 2
    rows = sweep(setup, scen, factors, a.runs, a.seed)
    write_json("pareto", rows, a.json)
    plot(rows, a.json.with_suffix(".png"))
    for r in rows:
        print(f"{r['scenario']} {r['method']:>9} x{r['factor']:<5g} clear {r['clearance_mean_m']:.3f} m "
              f"time {r['time_mean_s']:.1f} s success {r['successes']}/{r['runs']} coll {r['collisions']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
