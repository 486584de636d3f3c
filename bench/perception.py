"""`sapcope bench perception`: the paper's pose table on the simulated hallway.

People (built-in walkers, or a recorded `.npz` motion with `--motion`) are
rendered by every node's virtual cameras (simulated detector with the
reference noise of `[perception.sim_noise]`) and LiDAR; each node's pipeline
estimates positions and yaws. Methods:

- `cam_only`      node pipeline without LiDAR (single node);
- `cam_lidar`     node pipeline with LiDAR constraints (single node);
- `ground_plane`  naive baseline: the box's bottom centre back-projected to the floor
                  (no yaw: its yaw columns are those of cam_only's torso yaw, not scored);
- cooperative rows come from `bench.perception_coop.coop_rows(data)` when that
  module exists (see `BenchData`).

Scoring: per node and frame, estimates are matched to the people present
(linear_sum_assignment on horizontal distance, gate `MATCH_GATE_M`); matched
pairs give the position error (horizontal) and the yaw error (wrapped);
unmatched estimates are false positives and not scored (counted in
`false_positives`, misses in `missed`). Rows: {"method", "pos_mae_m",
"pos_rmse_m", "yaw_mae_deg", "yaw_rmse_deg", "n"} (+ diagnostic counts).

`--out DIR` writes `DIR/<method>.npz` with what was scored, one row per (frame,
node): t (T,), node (T,) index into `nodes`, nodes (N,), truth_xy (T, P, 2),
truth_yaw (T, P), est_xy (T, P, 2), est_yaw (T, P), est_joints (T, P, 17, 3),
NaN where a person was absent or missed; and `DIR/perception_error_map.png` (mean position error
per floor cell) and `DIR/perception_yaw_error_map.png` (mean absolute yaw error per floor cell, the
paper's Fig. 6), one panel per method (cooperative ones included).

Scenarios (`--scenario`, default both; rows tagged "scenario"): `walkers` (people walking the
hallway, `sim.walkers`) and `not_walking` (people standing and talking, turning on the spot,
bending over a bed, stepping sideways: `sim.non_walkers`; their truth yaw is where the torso
faces, not where they move); the second one's files go to `DIR/not_walking/`.

Mismatched detector (`--detector-noise 1,2,heavy`, `bench.detector_mismatch`): the simulated
detector's noise scaled or heavy-tailed while the estimator keeps its deployed model; rows
tagged "detector_noise"; files only for the first level.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from edge_node.pipeline import EdgeFrame, EdgePipeline
from edge_node.pose.yaw import torso_yaw
from schemas.config import load_site
from schemas.config.site import SiteConfig
from schemas.geometry import hallway_rects
from sim.camera import VirtualCamera
from sim.detector_noise import SimFrame, SimKeypointDetector
from sim.lidar import SimLidar
from sim.walkers import WalkRecording, record_walk

MATCH_GATE_M = 1.0
DEFAULT_SITE = Path(__file__).resolve().parent.parent / "deploy" / "site.toml"
# built-in scenarios: (people, duration s, seed offset)
SCENARIOS = ((4, 30.0, 0), (8, 30.0, 1))
# people who do not walk (sim.non_walkers): (people, duration s, seed offset)
NOT_WALKING = ((8, 30.0, 2), (8, 30.0, 3))
RATE_HZ = 10.0


@dataclass
class BenchData:
    """Everything the bench produced, for scoring and for the CL's cooperative rows.

    t (T,) frame times, truth_xy (T, P, 2), truth_yaw (T, P), present (T, P) bool,
    nodes: node ids, frames[method][node_id] = list of EdgeFrame (length T) for
    method in ("cam_only", "cam_lidar"); site: the SiteConfig used.
    """

    t: np.ndarray
    truth_xy: np.ndarray
    truth_yaw: np.ndarray
    present: np.ndarray
    nodes: list[str]
    frames: dict[str, dict[str, list[EdgeFrame]]]
    site: SiteConfig
    scenario: list[str] = field(default_factory=list)  # scenario name per frame


def _truth_from_motion(path: Path) -> WalkRecording:
    from sim.motion_replay import load_motion

    m = load_motion(path)
    present = m.present
    j = np.where(present[..., None, None], m.joints, 0.0)
    pos = 0.5 * (j[:, :, 11, :2] + j[:, :, 12, :2])
    t_, p_ = present.shape
    yaw = np.zeros((t_, p_))
    for k in range(t_):
        yaw[k], _ = torso_yaw(j[k], np.ones((p_, 17), bool))
    nose = np.where(present, j[:, :, 0, 2], np.nan)
    with np.errstate(all="ignore"):
        stature = np.nan_to_num(np.nanmedian(nose, axis=0) / 0.91, nan=1.7)
    joints = np.where(present[..., None, None], m.joints, np.nan)
    return WalkRecording(m.t, joints, np.where(present[..., None], pos, np.nan), np.where(present, yaw, np.nan), stature)


def simulate(site: SiteConfig, rec: WalkRecording, seed: int, scenario: str = "", noise=None,
             truth_site: SiteConfig | None = None) -> BenchData:
    """Render rec through every node's sensors and run both pipelines on the same data.

    noise: the simulated detector's `SimNoiseConfig` (default the site's reference
    `[perception.sim_noise]`); the estimator keeps the site's assumed model either way.
    With truth_site, the sensors are truth_site's cameras/LiDARs (the real mounting) and the
    pipelines use site's (e.g. a calibrated site file), matched by node id."""
    rng = np.random.default_rng(seed)
    noise = site.perception.sim_noise if noise is None else noise
    true_nodes = {n.id: n for n in (truth_site or site).nodes}
    rects = hallway_rects(site.hallway)
    nodes = [n.id for n in site.nodes]
    frames = {"cam_only": {n: [] for n in nodes}, "cam_lidar": {n: [] for n in nodes}}
    sensors = []
    for node in site.nodes:
        true = true_nodes[node.id]
        dets = [SimKeypointDetector(VirtualCamera(true.camera(c.id)), noise, rng) for c in node.cameras]
        lidar = SimLidar(true.lidar, rects, rng) if true.lidar is not None else None
        pipes = {m: EdgePipeline(node, site.perception, rects) for m in ("cam_only", "cam_lidar")}
        sensors.append((node, pipes, dets, lidar))
    present = np.all(np.isfinite(rec.joints), axis=(2, 3))
    for k, tk in enumerate(rec.t):
        pres = present[k]
        frame = SimFrame(joints=rec.joints[k][pres], person_id=np.flatnonzero(pres).astype(np.int64),
                         stature=rec.stature[pres])
        for node, pipes, dets, lidar in sensors:
            d2 = [d.detect(frame, float(tk)) for d in dets]
            scan = lidar.scan(frame, float(tk)) if lidar is not None else None
            frames["cam_only"][node.id].append(pipes["cam_only"].process(d2, scan, use_lidar=False))
            frames["cam_lidar"][node.id].append(pipes["cam_lidar"].process(d2, scan, use_lidar=True))
    truth_xy = np.where(present[..., None], rec.position, np.nan)
    truth_yaw = np.where(present, rec.yaw, np.nan)
    return BenchData(rec.t.copy(), truth_xy, truth_yaw, present, nodes, frames, site, [scenario] * len(rec.t))


def concat(parts: list[BenchData]) -> BenchData:
    """Join several scenario runs (people axes padded with absent people)."""
    pmax = max(p.truth_xy.shape[1] for p in parts)

    def pad(a, fill):
        w = [(0, 0)] * a.ndim
        w[1] = (0, pmax - a.shape[1])
        return np.pad(a, w, constant_values=fill)

    frames = {m: {n: sum((p.frames[m][n] for p in parts), []) for n in parts[0].nodes} for m in parts[0].frames}
    off = 0.0
    ts = []
    for p in parts:
        ts.append(p.t + off)
        off = ts[-1][-1] + 1.0
    return BenchData(
        np.concatenate(ts), np.concatenate([pad(p.truth_xy, np.nan) for p in parts]),
        np.concatenate([pad(p.truth_yaw, np.nan) for p in parts]),
        np.concatenate([pad(p.present, False) for p in parts]), parts[0].nodes, frames, parts[0].site,
        sum((p.scenario for p in parts), []),
    )


def match(est_xy: np.ndarray, truth_xy: np.ndarray, present: np.ndarray, gate: float = MATCH_GATE_M) -> np.ndarray:
    """Match estimates (E, 2) to present truth (P, 2): -> person index per estimate (-1 unmatched)."""
    out = np.full(est_xy.shape[0], -1)
    idx = np.flatnonzero(present)
    if est_xy.shape[0] == 0 or idx.size == 0:
        return out
    D = np.linalg.norm(est_xy[:, None, :] - truth_xy[None, idx, :], axis=-1)
    r, c = linear_sum_assignment(np.where(D <= gate, D, 1e6))
    ok = D[r, c] <= gate
    out[r[ok]] = idx[c[ok]]
    return out


@dataclass
class Scored:
    """Per-method arrays (one row per frame x node) as written to `<method>.npz`."""

    t: np.ndarray
    node: np.ndarray
    truth_xy: np.ndarray
    truth_yaw: np.ndarray
    est_xy: np.ndarray
    est_yaw: np.ndarray
    est_joints: np.ndarray
    false_positives: int = 0
    yaw_scored: bool = True


def score_estimates(data: BenchData, estimates, yaw_scored: bool = True) -> Scored:
    """estimates: iterable of (frame index k, node index, est_xy (E, 2), est_yaw (E,), est_joints (E, 17, 3))."""
    T, P = data.truth_xy.shape[:2]
    rows_t, rows_n, exy, eyaw, ej, txy, tyaw = [], [], [], [], [], [], []
    fp = 0
    for k, ni, xy, yaw, joints in estimates:
        m = match(xy, np.nan_to_num(data.truth_xy[k]), data.present[k])
        fp += int(np.sum(m < 0))
        a = np.full((P, 2), np.nan)
        b = np.full(P, np.nan)
        c = np.full((P, 17, 3), np.nan)
        ok = m >= 0
        a[m[ok]] = xy[ok]
        b[m[ok]] = yaw[ok]
        c[m[ok]] = joints[ok]
        rows_t.append(data.t[k])
        rows_n.append(ni)
        exy.append(a)
        eyaw.append(b)
        ej.append(c)
        txy.append(data.truth_xy[k])
        tyaw.append(data.truth_yaw[k])
    return Scored(np.array(rows_t), np.array(rows_n), np.array(txy), np.array(tyaw), np.array(exy), np.array(eyaw),
                  np.array(ej), fp, yaw_scored)


def table_row(method: str, s: Scored) -> dict:
    e, _ = _pos_errors(s)
    ye, _ = yaw_errors(s)
    row = {
        "method": method,
        "pos_mae_m": float(e.mean()) if e.size else float("nan"),
        "pos_rmse_m": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
        "yaw_mae_deg": float(ye.mean()) if (ye.size and s.yaw_scored) else None,
        "yaw_rmse_deg": float(np.sqrt(np.mean(ye**2))) if (ye.size and s.yaw_scored) else None,
        "n": int(e.size),
        "false_positives": int(s.false_positives),
        "pos_p95_m": float(np.percentile(e, 95)) if e.size else float("nan"),
    }
    return row


def _node_estimates(data: BenchData, method: str, which: str = "pose"):
    for ni, node in enumerate(data.nodes):
        for k, f in enumerate(data.frames[method][node]):
            if which == "ground":
                yield k, ni, f.ground_plane_xy, f.yaw, f.joints
            else:
                yield k, ni, f.position, f.yaw, f.joints


def score_all(data: BenchData) -> dict[str, Scored]:
    return {
        "cam_only": score_estimates(data, _node_estimates(data, "cam_only")),
        "cam_lidar": score_estimates(data, _node_estimates(data, "cam_lidar")),
        "ground_plane": score_estimates(data, _node_estimates(data, "cam_only", "ground"), yaw_scored=False),
    }


def write_npz(out: Path, method: str, s: Scored, nodes: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / f"{method}.npz", t=s.t, node=s.node, nodes=np.array(nodes), truth_xy=s.truth_xy,
                        truth_yaw=s.truth_yaw, est_xy=s.est_xy, est_yaw=s.est_yaw, est_joints=s.est_joints)


def _pos_errors(s: Scored) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal position error (n,) [m] of the matched estimates and their truth xy (n, 2)."""
    ok = np.isfinite(s.est_xy[..., 0]) & np.isfinite(s.truth_xy[..., 0])
    return np.linalg.norm(s.est_xy - s.truth_xy, axis=-1)[ok], s.truth_xy[ok]


def yaw_errors(s: Scored) -> tuple[np.ndarray, np.ndarray]:
    """Absolute wrapped yaw error (n,) [deg] of the matched estimates and their truth xy (n, 2)."""
    ok = np.isfinite(s.est_xy[..., 0]) & np.isfinite(s.truth_xy[..., 0]) & np.isfinite(s.est_yaw)
    ok &= np.isfinite(s.truth_yaw)
    return np.degrees(np.abs(np.angle(np.exp(1j * (s.est_yaw - s.truth_yaw)))))[ok], s.truth_xy[ok]


def _floor_map(path: Path, panels: dict[str, tuple[np.ndarray, np.ndarray, str]], rects: np.ndarray, vmax: float,
               label: str, cell: float = 0.5) -> None:
    """PNG: the mean of a per-estimate error per floor cell, one panel per entry
    name -> (errors (n,), truth xy (n, 2), panel title)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    x0, x1 = rects[:, 0].min(), rects[:, 1].max()
    y0, y1 = rects[:, 2].min(), rects[:, 3].max()
    xe = np.arange(x0, x1 + cell, cell)
    ye = np.arange(y0, y1 + cell, cell)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 5.2), squeeze=False)
    im = None
    for ax, (name, (e, xy, title)) in zip(axes[0], panels.items()):
        tot, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], [xe, ye], weights=e)
        cnt, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], [xe, ye])
        with np.errstate(invalid="ignore"):
            mean = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
        im = ax.pcolormesh(xe, ye, mean.T, vmin=0, vmax=vmax, cmap="magma_r", shading="flat")
        for r in rects:
            ax.add_patch(Rectangle((r[0], r[2]), r[1] - r[0], r[3] - r[2], fill=False, lw=0.8, ec="k"))
        ax.set_aspect("equal")
        ax.set_title(title if e.size else name, fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    if im is not None:
        fig.colorbar(im, ax=axes[0].tolist(), label=label, shrink=0.8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def error_map(path: Path, scored: dict[str, Scored], rects: np.ndarray, cell: float = 0.5) -> None:
    """PNG: mean position error per floor cell, one panel per method (like the paper's heatmaps)."""
    panels = {}
    for name, s in scored.items():
        e, xy = _pos_errors(s)
        panels[name] = (e, xy, f"{name}\nMAE {e.mean():.3f} m" if e.size else name)
    _floor_map(path, panels, rects, 0.4, "mean position error (m)", cell)


def yaw_error_map(path: Path, scored: dict[str, Scored], rects: np.ndarray, cell: float = 0.5) -> None:
    """PNG: mean absolute yaw error per floor cell (the paper's Fig. 6), one panel per method that
    estimates a yaw (ground_plane has none)."""
    panels = {}
    for name, s in scored.items():
        if not s.yaw_scored:
            continue
        e, xy = yaw_errors(s)
        title = f"{name}\nyaw MAE {e.mean():.1f}, RMSE {np.sqrt(np.mean(e**2)):.1f} deg" if e.size else name
        panels[name] = (e, xy, title)
    if panels:
        _floor_map(path, panels, rects, 30.0, "mean absolute yaw error (deg)", cell)


def coop_hook():
    """bench.perception_coop.coop_rows(data: BenchData, out: Path | None) -> list[dict], if present."""
    try:
        mod = importlib.import_module("bench.perception_coop")
    except ImportError:
        return None
    return getattr(mod, "coop_rows", None)


def build_data(site: SiteConfig, motion: Path | None, seed: int, quick: bool = False, noise=None,
               scenario: str = "walkers", truth_site: SiteConfig | None = None) -> BenchData:
    """The bench's world: a recorded motion, or the built-in `scenario`: "walkers" (SCENARIOS) or
    "not_walking" (NOT_WALKING: people standing and talking, turning on the spot, bending, stepping
    sideways, `sim.non_walkers`). truth_site: see `simulate`."""
    if motion is not None:
        return simulate(site, _truth_from_motion(motion), seed, motion.stem, noise, truth_site)
    parts = []
    if scenario == "not_walking":
        from sim.non_walkers import record_non_walkers

        for n, dur, off in NOT_WALKING:
            dur = min(dur, 6.0) if quick else dur
            rec = record_non_walkers(n, dur, 1.0 / RATE_HZ, seed=seed * 100 + off)
            parts.append(simulate(site, rec, seed * 100 + off + 7, f"still{n}", noise, truth_site))
        return concat(parts)
    for n, dur, off in SCENARIOS:
        dur = min(dur, 6.0) if quick else dur
        rec = record_walk(n, dur, 1.0 / RATE_HZ, seed=seed * 100 + off)
        parts.append(simulate(site, rec, seed * 100 + off + 7, f"walk{n}", noise, truth_site))
    return concat(parts)


def run(site_path: Path, motion: Path | None, seed: int, out: Path | None, quick: bool = False,
        log=print, detector_noise: list[str] | None = None, scenarios: tuple[str, ...] = ("walkers",),
        truth_site_path: Path | None = None) -> list[dict]:
    """The table. detector_noise: levels of `bench.detector_mismatch` (rows tagged "detector_noise"),
    None: the reference detector only (untagged); scenarios: built-in worlds (rows tagged "scenario",
    the first one's files written to `out`, the others' to `out/<scenario>/`); truth_site_path: a site whose
    cameras simulate the sensors while the pipelines use site_path's (e.g. a calibrated site file)."""
    from bench.detector_mismatch import mismatched_noise

    site = load_site(site_path)
    truth_site = load_site(truth_site_path) if truth_site_path is not None else None
    rows = []
    for level in (detector_noise or [None]):
        noise = None if level is None else mismatched_noise(site.perception.sim_noise, level)
        for si, scen in enumerate((motion.stem,) if motion is not None else scenarios):
            t0 = time.perf_counter()
            data = build_data(site, motion, seed, quick, noise, scen, truth_site)
            tag = {"scenario": scen} | ({} if level is None else {"detector_noise": level})
            log(f"{tag}: simulated {len(data.t)} frames x {len(data.nodes)} nodes in {time.perf_counter() - t0:.1f} s")
            where = None
            if out is not None and level in (None, (detector_noise or [None])[0]):
                where = out if si == 0 else out / scen
            scored = score_all(data)
            part = [table_row(m, s) for m, s in scored.items()]
            hook = coop_hook()
            if hook is not None:
                part.extend(hook(data, where))
            rows.extend({**r, **tag} for r in part)
            if where is not None:
                for m, s in scored.items():
                    write_npz(where, m, s, data.nodes)
                maps = dict(scored)
                for r in part[len(scored):]:  # the cooperative rows' files, written by the hook
                    f = where / f"{r['method']}.npz"
                    if f.is_file():
                        z = np.load(f)
                        maps[r["method"]] = Scored(z["t"], z["node"], z["truth_xy"], z["truth_yaw"], z["est_xy"],
                                                   z["est_yaw"], z["est_joints"])
                error_map(where / "perception_error_map.png", maps, hallway_rects(site.hallway))
                yaw_error_map(where / "perception_yaw_error_map.png", maps, hallway_rects(site.hallway))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="sapcope bench perception", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True, help="write the table rows here")
    ap.add_argument("--motion", type=Path, default=None, help="recorded motion .npz (t, joints) instead of walkers")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="folder for <method>.npz and the error-map PNG")
    ap.add_argument("--site", type=Path, default=DEFAULT_SITE, help="site config (default deploy/site.toml)")
    ap.add_argument("--quick", action="store_true", help="short scenarios (checking only)")
    ap.add_argument("--detector-noise", default=None, metavar="LEVELS",
                    help="mismatched detector: comma-separated levels, a scale of the reference noise (e.g. 1,2) "
                         "or 'heavy' (bench.detector_mismatch); the estimator keeps the deployed model")
    ap.add_argument("--scenario", default="walkers,not_walking",
                    help="built-in worlds, comma separated: walkers, not_walking (default both)")
    ap.add_argument("--truth-site", type=Path, default=None,
                    help="simulate the sensors with this site's cameras (the true mounting) while the pipelines use "
                    "--site's (e.g. a calibrated site file from `sapcope bench calibration`)")
    args = ap.parse_args(argv)
    try:
        from bench.detector_mismatch import parse_levels

        levels = parse_levels(args.detector_noise) if args.detector_noise is not None else None
        scen = tuple(x.strip() for x in args.scenario.split(",") if x.strip())
        bad = [x for x in scen if x not in ("walkers", "not_walking")]
        if bad or not scen:
            raise ValueError(f"--scenario: unknown {', '.join(bad) or '(none)'}; use walkers and/or not_walking")
        rows = run(args.site, args.motion, args.seed, args.out, args.quick, log=lambda s: print(s, file=sys.stderr),
                   detector_noise=levels, scenarios=scen, truth_site_path=args.truth_site)
    except (ValueError, OSError) as exc:
        print(f"bench perception: {exc}", file=sys.stderr)
        return 2
    try:
        from bench.common import write_json
    except ImportError:
        write_json = None
    if write_json is not None:
        write_json("perception", rows, args.json)
    else:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"bench": "perception", "rows": rows}, indent=2))
    for r in rows:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
