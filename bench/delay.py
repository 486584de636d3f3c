"""`sapcope bench delay`: detection quality of the central layer under network delay.

Reproduces the paper's delay experiment in-process with a simulated clock:
people walk the hallway (`sim.truth_world.simulate_world`), two nodes report
detections at their camera rate (`sim.edge_frames` / `sim.node_detections`), every message is delayed by a fixed delay
plus jitter before the central layer sees it, and the central layer's output
at each publish tick is scored against the truth *at that tick*.

Detections: by default the full simulated edge pipeline (`sim.edge_frames`);
with `--source synthetic` the node-level noise model `sim.node_detections.NoiseModel`
(the edge node's measured accuracy, not its camera pipeline).

Delay model: per message `delay = d + jitter`, jitter ~ N(0, (j)^2) with
`j = jitter_frac * d` (default 0.2, i.e. 200 +- 40 ms) or `--jitter-ms`, the
total clipped at >= 0; messages can therefore arrive out of order.

Scoring at each tick t (20 Hz, after a 2 s warm-up; `sim.cl_loop`): confirmed output
objects vs the true people at t (`central_layer.track_score.Score`), Hungarian on
distance with a 0.5 m match radius: TP/FP/FN -> f1, recall; `de_m` mean position
error of matches, `ae_deg` mean absolute yaw error of matches.

Rows: {"delay_ms", "mode", "f1", "recall", "de_m", "ae_deg"} for modes
`baseline` and `delay_aware`. With `--fir-reference` also {"delay_ms", "mode":
"fir_reference", "de_m"} in `<stem>_fir.json` (`fir_reference_rows`: what the
best fixed linear predictor of the same delayed detections achieves).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from bench.common import write_json
from central_layer.frames import NodeFrame
from central_layer.track_score import MATCH_RADIUS_M
from central_layer.tracker import Tracker
from schemas.config.tracking import TrackerConfig
from sim.cl_loop import run_cl, run_cl_with
from sim.edge_frames import edge_frames
from sim.node_detections import covered, delay_frames, jitter_s, synthetic_frames
from sim.ped_replay import ReplayFileError
from sim.recorded_world import recorded_world
from sim.truth_world import World, simulate_world


def bench_inputs(n_people: int, duration_s: float, seed: int, source: str) -> tuple[World, list[NodeFrame]]:
    """The walkers (world seed `seed`) and their undelayed node frames (seed + 1) from `source`."""
    world = simulate_world(n_people, duration_s, seed)
    frames = edge_frames(world, seed=seed + 1) if source == "edge" else synthetic_frames(world, seed=seed + 1)
    return world, frames


def delay_rows(
    delays_ms: list[float],
    *,
    n_people: int = 6,
    duration_s: float = 40.0,
    seed: int = 0,
    jitter_frac: float = 0.2,
    jitter_ms: float | None = None,
    cfg: TrackerConfig | None = None,
    source: str = "edge",
    inputs: tuple[World, list[NodeFrame]] | None = None,
) -> list[dict]:
    """The delay table: one row per (delay, mode). source: "edge" (full edge pipeline) or "synthetic";
    `inputs`: the `bench_inputs(n_people, duration_s, seed, source)` already made."""
    cfg = cfg or TrackerConfig()
    world, frames = inputs or bench_inputs(n_people, duration_s, seed, source)
    rows = []
    for d in delays_ms:
        fr = delay_frames(frames, d / 1000.0, jitter_s(d, jitter_frac, jitter_ms), seed=seed + 2)
        for mode in ("baseline", "delay_aware"):
            s = run_cl(fr, world, mode, cfg, covered=covered)
            rows.append({"delay_ms": float(d), "mode": mode, **s.row()})
    return rows


def clock_offset_rows(
    offset_ms: float = 80.0,
    *,
    delay_ms: float = 50.0,
    n_people: int = 6,
    duration_s: float = 40.0,
    seed: int = 0,
    node: str = "isn1",
    cfg: TrackerConfig | None = None,
) -> list[dict]:
    """Delay-aware tracking with and without a node whose clock runs `offset_ms` off (estimation on).

    Synthetic node-level frames (`synthetic_frames`, independent camera phases per node)."""
    cfg = cfg or TrackerConfig()
    world = simulate_world(n_people, duration_s, seed)
    rows = []
    for off in (0.0, offset_ms):
        frames = synthetic_frames(world, seed=seed + 1, clock_offsets_s={node: off / 1000.0})
        fr = delay_frames(frames, delay_ms / 1000.0, 0.2 * delay_ms / 1000.0, seed=seed + 2)
        cl = Tracker(cfg)
        # scored after a 10 s warm-up for both runs: the estimator needs people moving through
        # the overlap of the nodes before it can see the offset
        s = run_cl_with(cl, fr, world, warmup_s=10.0)
        rows.append(
            {
                "clock_offset_ms": off,
                "node": node,
                "delay_ms": delay_ms,
                **s.row(),
                "estimated_offset_ms": round(1000.0 * cl.clock.offset(node), 2),
            }
        )
    return rows


FIR_WINDOW = 20  # detections (2 s at 10 Hz) the reference predictor looks back


def fir_reference_rows(
    frames: list[NodeFrame], world: World, delays_ms: list[float], *, delay_seed: int, jitter_frac: float = 0.2,
    jitter_ms: float | None = None, rate_hz: float = 10.0, tick_hz: float = 20.0, warmup_s: float = 2.0,
) -> list[dict]:
    """How much of the growth of `de_m` with delay the data impose: the best fixed linear predictor.

    For each delay, the frames (camera rate `rate_hz`) are delayed as in `delay_rows`
    (`delay_seed`: the same seed gives the same delays); at every tick t and for
    every node, the newest frame that has arrived is taken, and each person in it whose
    last FIR_WINDOW detections by that node are gap-free (identity from the truth, a
    help no tracker has) gives one sample: the window's positions relative to the newest
    one, r_i = p_{k-i} - p_k (i = 1..W), and the target truth(t) - p_k. The predictor

        truth(t) - p_k ~= sum_i a_i r_i        (the same a for x and y)

    is fitted by least squares *on the very samples it is scored on* (in-sample: no
    fixed predictor of these windows does better on them). Row: {"delay_ms", "mode":
    "fir_reference", "de_m"} (mean distance). Its de_m(200) / de_m(0) is the growth
    the extrapolation horizon alone causes for a predictor of this class.
    """
    W = FIR_WINDOW
    by_track: dict[tuple[str, int], list[tuple[float, np.ndarray]]] = {}
    seq_of: dict[int, list[tuple[str, int, int]]] = {}  # id(frame) -> [(node, person, index in its sequence)]
    for f in sorted(frames, key=lambda f: f.stamp):
        pos, _ = world.at(f.stamp)
        if f.n_persons == 0 or pos.shape[0] == 0:
            continue
        D = np.linalg.norm(f.pose[:, None, :2] - pos[None], axis=-1)
        r, c = linear_sum_assignment(np.where(D <= MATCH_RADIUS_M, D, 1e6))
        ok = D[r, c] <= MATCH_RADIUS_M
        for a, b in zip(r[ok].tolist(), c[ok].tolist()):
            s = by_track.setdefault((f.node_id, b), [])
            s.append((f.stamp, f.pose[a, :2]))
            seq_of.setdefault(id(f), []).append((f.node_id, b, len(s) - 1))
    rows = []
    for d in delays_ms:
        fr = delay_frames(frames, d / 1000.0, jitter_s(d, jitter_frac, jitter_ms), seed=delay_seed)
        # delay_frames keeps the order: fr[n] is frames[n] delayed
        order = sorted(range(len(fr)), key=lambda n: fr[n].arrival)
        newest: dict[str, int] = {}
        X, Y, i, t = [], [], 0, world.t[0]
        while t <= world.t[-1]:
            while i < len(order) and fr[order[i]].arrival <= t:
                n = order[i]
                m = newest.get(fr[n].node_id)
                if m is None or frames[m].stamp < frames[n].stamp:
                    newest[fr[n].node_id] = n
                i += 1
            if t >= world.t[0] + warmup_s:
                truth, _ = world.at(t)
                for n in newest.values():
                    for node, b, k in seq_of.get(id(frames[n]), ()):
                        s = by_track[(node, b)]
                        if k < W or s[k][0] - s[k - W][0] > (W + 0.5) / rate_hz or not covered(truth[b : b + 1])[0]:
                            continue
                        p = np.array([q for _, q in s[k - W : k + 1]])
                        X.append(p[:-1][::-1] - p[-1])
                        Y.append(truth[b] - p[-1])
            t += 1.0 / tick_hz
        X, Y = np.array(X), np.array(Y)  # (S, W, 2), (S, 2)
        A = np.concatenate([X[:, :, 0], X[:, :, 1]])
        a, *_ = np.linalg.lstsq(A, np.concatenate([Y[:, 0], Y[:, 1]]), rcond=None)
        err = np.linalg.norm(np.einsum("i,sij->sj", a, X) - Y, axis=1)
        rows.append({"delay_ms": float(d), "mode": "fir_reference", "de_m": round(float(err.mean()), 4)})
    return rows


def plot_rows(rows: list[dict], path: Path, fir_rows: list[dict] = ()) -> None:
    """Position and yaw error against the injected delay, per mode (PNG); `fir_rows` dotted on the first."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for mode, style in (("baseline", "s--"), ("delay_aware", "o-")):
        sel = sorted((r for r in rows if r["mode"] == mode), key=lambda r: r["delay_ms"])
        delays = [r["delay_ms"] for r in sel]
        axes[0].plot(delays, [r["de_m"] for r in sel], style, label=mode)
        axes[1].plot(delays, [r["ae_deg"] for r in sel], style, label=mode)
    if fir_rows:
        sel = sorted(fir_rows, key=lambda r: r["delay_ms"])
        axes[0].plot([r["delay_ms"] for r in sel], [r["de_m"] for r in sel], "^:", color="grey",
                     label="fir_reference")
    axes[0].set_ylabel("position error de [m]")
    axes[1].set_ylabel("yaw error ae [deg]")
    for ax in axes:
        ax.set_xlabel("injected delay [ms]")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("central-layer tracks under network delay")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="sapcope bench delay", description=__doc__.split("\n")[0])
    ap.add_argument("--delays", default="0,50,100,200", help="fixed delays in ms, comma separated")
    ap.add_argument("--jitter-ms", type=float, default=None, help="jitter sd in ms (default: 20 %% of the delay)")
    ap.add_argument("--people", type=int, default=6)
    ap.add_argument("--duration", type=float, default=40.0, help="simulated seconds per run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clock-offset-ms", type=float, default=None, help="also run the clock-offset check")
    ap.add_argument("--source", choices=("edge", "synthetic"), default="edge",
                    help="node frames from the full edge pipeline (default) or the node-level noise model")
    ap.add_argument("--fir-reference", action="store_true",
                    help="also fit the best fixed linear predictor of the delayed detections (fir_reference_rows)")
    ap.add_argument("--pedestrians", type=Path, default=None, metavar="CSV",
                    help="recorded walkers (t,id,x,y) instead of the simulated ones: windows of the recording "
                         "inside the hallway's coverage (sim.recorded_world; e.g. sim/data/crowds/eth.csv)")
    ap.add_argument("--windows", type=int, default=3, help="with --pedestrians: how many windows")
    ap.add_argument("--window-s", type=float, default=40.0, help="with --pedestrians: seconds per window")
    ap.add_argument("--quick", action="store_true", help="12 s of synthetic frames (checking only)")
    ap.add_argument("--json", default=None, help="write rows to this path")
    a = ap.parse_args(argv)
    delays = [float(x) for x in a.delays.split(",") if x.strip()]
    if a.quick:
        a.duration, a.source = min(a.duration, 12.0), "synthetic"
        a.window_s = min(a.window_s, 12.0)
    tag = {}
    if a.pedestrians is not None:
        try:
            world, windows = recorded_world(a.pedestrians, a.windows, a.window_s)
        except (ReplayFileError, ValueError) as exc:
            print(f"bench delay: {exc}", file=sys.stderr)
            return 2
        for w in windows:
            print(f"bench delay: window t0={w.t0:.1f} s, strip x0={w.x0:.2f} m yc={w.yc:.2f} m, "
                  f"{w.person_s:.0f} person-s", file=sys.stderr)
        fr = edge_frames(world, seed=a.seed + 1) if a.source == "edge" else synthetic_frames(world, seed=a.seed + 1)
        inputs = (world, fr)
        tag = {"walkers": f"recorded:{a.pedestrians.name}"}
    else:
        inputs = bench_inputs(a.people, a.duration, a.seed, a.source)
    rows = [{**r, **tag} for r in delay_rows(delays, seed=a.seed, jitter_ms=a.jitter_ms, inputs=inputs)]
    for r in rows:
        print(json.dumps(r))
    fir = []
    if a.fir_reference:
        fir = fir_reference_rows(inputs[1], inputs[0], delays, delay_seed=a.seed + 2, jitter_ms=a.jitter_ms)
        for r in fir:
            print(json.dumps(r))
    extra = []
    if a.clock_offset_ms is not None:
        extra = clock_offset_rows(a.clock_offset_ms, n_people=a.people, duration_s=a.duration, seed=a.seed)
        for r in extra:
            print(json.dumps(r))
    if a.json:
        write_json("delay", rows, a.json)
        plot_rows(rows, Path(a.json).with_suffix(".png"), fir)
        if fir:
            write_json("delay_fir_reference", fir, Path(a.json).with_name(Path(a.json).stem + "_fir.json"))
        if extra:
            write_json("delay_clock_offset", extra, Path(a.json).with_name(Path(a.json).stem + "_clock.json"))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
