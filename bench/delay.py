"""`sapcope bench delay`: detection quality of the central layer under network delay.

Reproduces the paper's delay experiment in-process with a simulated clock:
people walk the hallway (`simulate_world`), two nodes report node-level
detections at their camera rate, every message is delayed by a fixed delay
plus jitter before the central layer sees it, and the central layer's output
at each publish tick is scored against the truth *at that tick*.

Detections (stated plainly): node frames are generated from the walkers'
true positions and headings with this node-level noise model (the edge
node's measured accuracy, not its full camera pipeline), documented in
`NoiseModel`: anisotropic position noise (larger along the viewing ray,
growing with distance from the node), torso-yaw noise with front/back flips,
3 % missed people, false detections, camera rate 10 Hz with an independent
phase per node, edge processing latency 30 +- 5 ms.

Delay model: per message `delay = d + jitter`, jitter ~ N(0, (j)^2) with
`j = jitter_frac * d` (default 0.2, i.e. 200 +- 40 ms) or `--jitter-ms`, the
total clipped at >= 0; messages can therefore arrive out of order.

Scoring at each tick t (20 Hz, after a 2 s warm-up): confirmed output
objects vs the true people at t, Hungarian on distance with a 0.5 m match
radius: TP/FP/FN -> f1, recall; `de_m` mean position error of matches,
`ae_deg` mean absolute yaw error of matches.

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
from central_layer.baseline import BaselineFuser
from central_layer.ekf import wrap_angle
from central_layer.frames import NodeFrame
from central_layer.tracker import Tracker, TrackSet
from schemas.config.tracking import TrackerConfig

MATCH_RADIUS_M = 0.5


@dataclass(frozen=True)
class NoiseModel:
    """Node-level detection noise (see module docstring)."""

    sigma_across_m: float = 0.05
    sigma_along_m: float = 0.07
    sigma_along_per_m: float = 0.012  # growth of the along-ray sd with horizontal range (m/m)
    yaw_sigma_rad: float = 0.14
    yaw_flip_prob: float = 0.04
    miss_prob: float = 0.03
    false_rate: float = 0.05  # false detections per frame
    rate_hz: float = 10.0
    proc_latency_s: float = 0.03
    proc_jitter_s: float = 0.005


@dataclass(frozen=True)
class NodeSpec:
    """A node: id, ceiling position (x, y) and the box it covers [x0, x1, y0, y1]."""

    node_id: str
    centre: tuple[float, float]
    region: tuple[float, float, float, float]


NODES = (
    NodeSpec("isn1", (4.5, 0.0), (0.0, 9.5, -1.75, 1.75)),
    NodeSpec("isn2", (13.0, 2.0), (7.0, 16.0, -1.75, 10.0)),
)


@dataclass(frozen=True)
class World:
    """Truth sampled at dt: t (T,), position (T, P, 2), yaw (T, P), velocity (T, P, 2)."""

    t: np.ndarray
    position: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Truth at time t, linearly interpolated between samples (yaw along the shorter arc)."""
        dt = self.t[1] - self.t[0]
        u = float(np.clip((t - self.t[0]) / dt, 0.0, len(self.t) - 1.0))
        k = min(int(u), len(self.t) - 2)
        w = u - k
        pos = (1.0 - w) * self.position[k] + w * self.position[k + 1]
        yaw = wrap_angle(self.yaw[k] + w * wrap_angle(self.yaw[k + 1] - self.yaw[k]))
        return pos, yaw


_CENTRELINE = np.array([[0.8, 0.0], [14.25, 0.0], [14.25, 9.2]])


def _dense_polyline(pts: np.ndarray, step: float = 0.02, corner_r: float = 1.2) -> np.ndarray:
    """Centreline sampled every `step` m with the corner rounded to radius `corner_r`."""
    a, c, b = pts
    d1 = (c - a) / np.linalg.norm(c - a)
    d2 = (b - c) / np.linalg.norm(b - c)
    p1, p2 = c - d1 * corner_r, c + d2 * corner_r
    seg1 = a + np.outer(np.arange(0, np.linalg.norm(p1 - a), step), d1)
    ang0 = np.arctan2(d1[1], d1[0]) + np.pi / 2  # left turn: centre on the left
    centre = p1 + corner_r * np.array([-d1[1], d1[0]])
    th = np.arange(0, np.pi / 2, step / corner_r)
    arc = centre + corner_r * np.stack([np.cos(ang0 - np.pi + th), np.sin(ang0 - np.pi + th)], -1)
    seg2 = p2 + np.outer(np.arange(0, np.linalg.norm(b - p2), step), d2)
    return np.vstack([seg1, arc, seg2, b[None]])


def simulate_world(n_people: int, duration_s: float, seed: int, dt: float = 0.01) -> World:
    """Pedestrians walking the L-shaped hallway, sampled every dt.

    Each person walks the hallway centreline in their own lane at their own
    preferred speed (N(1.2, 0.15) m/s), steering with pure pursuit towards a
    point 2 m ahead in the lane (turn rate <= 1.5 rad/s), changes lane now and
    then, stops now and then for 1-3 s, and at the end of the hallway turns
    around (a slow U-turn) into a new lane. People walking both ways meet
    and pass each other. Heading = walking direction (the torso faces it).
    """
    rng = np.random.default_rng(seed)
    line = _dense_polyline(_CENTRELINE)
    tang = np.gradient(line, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    normal = np.stack([-tang[:, 1], tang[:, 0]], -1)
    L = line.shape[0]
    P = n_people
    idx = rng.integers(int(0.05 * L), int(0.95 * L), P)
    direction = np.where(rng.random(P) < 0.5, 1, -1)
    lane = rng.uniform(-0.9, 0.9, P)
    pos = line[idx] + lane[:, None] * normal[idx]
    heading = np.arctan2(tang[idx, 1] * direction, tang[idx, 0] * direction)
    pref = np.clip(rng.normal(1.2, 0.15, P), 0.8, 1.6)
    speed = pref.copy()
    stop_until = np.full(P, -1.0)
    T = int(round(duration_s / dt)) + 1
    out_p = np.empty((T, P, 2))
    out_y = np.empty((T, P))
    out_v = np.empty((T, P, 2))
    look = int(2.0 / 0.02)
    for k in range(T):
        t = k * dt
        # nearest centreline sample (searched near the last one)
        for i in range(P):
            lo, hi = max(0, idx[i] - 30), min(L, idx[i] + 31)
            idx[i] = lo + int(np.argmin(np.sum((line[lo:hi] - pos[i]) ** 2, axis=1)))
        at_end = ((direction > 0) & (idx >= L - 1 - 15)) | ((direction < 0) & (idx <= 15))
        direction = np.where(at_end, -direction, direction)
        lane = np.where(at_end, rng.uniform(-0.9, 0.9, P), lane)
        # occasional lane change and stop
        lane = np.where(rng.random(P) < dt / 15.0, rng.uniform(-0.9, 0.9, P), lane)
        start_stop = (rng.random(P) < dt / 25.0) & (stop_until < t)
        stop_until = np.where(start_stop, t + rng.uniform(1.0, 3.0, P), stop_until)
        j = np.clip(idx + direction * look, 0, L - 1)
        target = line[j] + lane[:, None] * normal[j]
        err = np.angle(np.exp(1j * (np.arctan2(target[:, 1] - pos[:, 1], target[:, 0] - pos[:, 0]) - heading)))
        turn = np.clip(2.0 * err, -1.5, 1.5)
        want = np.where(stop_until > t, 0.0, pref * np.clip(1.0 - np.abs(err) / 2.0, 0.35, 1.0))
        speed = speed + np.clip(want - speed, -1.5 * dt, 1.0 * dt)  # decelerate <= 1.5, accelerate <= 1 m/s^2
        heading = np.angle(np.exp(1j * (heading + np.where(speed > 0.05, turn, 0.0) * dt)))
        vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        out_p[k], out_y[k], out_v[k] = pos, heading, vel
        pos = pos + vel * dt
    return World(np.arange(T) * dt, out_p, out_y, out_v)


def _in_region(p: np.ndarray, r: tuple[float, float, float, float]) -> np.ndarray:
    return (p[:, 0] >= r[0]) & (p[:, 0] <= r[1]) & (p[:, 1] >= r[2]) & (p[:, 1] <= r[3])


def synthetic_frames(
    world: World,
    nodes: tuple[NodeSpec, ...] = NODES,
    noise: NoiseModel = NoiseModel(),
    seed: int = 0,
    clock_offsets_s: dict[str, float] | None = None,
) -> list[NodeFrame]:
    """Node frames (pose-level, no views) from the truth; `arrival` = capture + processing.

    `clock_offsets_s[node]` is added to that node's stamps (its clock runs off);
    arrival times stay on the true clock.
    """
    rng = np.random.default_rng(seed)
    offsets = clock_offsets_s or {}
    out = []
    period = 1.0 / noise.rate_hz
    for spec in nodes:
        phase = rng.uniform(0, period)
        t = world.t[0] + phase
        while t <= world.t[-1]:
            pos, yaw = world.at(t)
            seen = _in_region(pos, spec.region) & (rng.random(pos.shape[0]) >= noise.miss_prob)
            idx = np.flatnonzero(seen)
            P = idx.size
            ray = pos[idx] - np.asarray(spec.centre)
            rng_m = np.linalg.norm(ray, axis=1)
            e = np.where(rng_m[:, None] > 1e-6, ray / np.maximum(rng_m, 1e-6)[:, None], np.array([1.0, 0.0]))
            n = np.stack([-e[:, 1], e[:, 0]], -1)
            s_al = noise.sigma_along_m + noise.sigma_along_per_m * rng_m
            s_ac = np.full(P, noise.sigma_across_m)
            C = s_al[:, None, None] ** 2 * e[:, :, None] * e[:, None, :] + s_ac[:, None, None] ** 2 * n[:, :, None] * n[:, None, :]
            meas = pos[idx] + rng.normal(size=(P, 1)) * s_al[:, None] * e + rng.normal(size=(P, 1)) * s_ac[:, None] * n
            y = yaw[idx] + rng.normal(0, noise.yaw_sigma_rad, P)
            y = np.where(rng.random(P) < noise.yaw_flip_prob, y + np.pi, y)
            score = rng.uniform(0.6, 1.0, P)
            nf = rng.poisson(noise.false_rate)
            if nf:
                r = spec.region
                fp = np.stack([rng.uniform(r[0], r[1], nf), rng.uniform(r[2], r[3], nf)], -1)
                meas = np.concatenate([meas, fp])
                C = np.concatenate([C, np.broadcast_to(np.eye(2) * 0.08**2, (nf, 2, 2))])
                y = np.concatenate([y, rng.uniform(-np.pi, np.pi, nf)])
                score = np.concatenate([score, rng.uniform(0.3, 0.6, nf)])
            K = meas.shape[0]
            pose = np.concatenate([meas, wrap_angle(y)[:, None]], axis=1)
            pose_cov = np.zeros((K, 3, 3))
            pose_cov[:, :2, :2] = C
            pose_cov[:, 2, 2] = noise.yaw_sigma_rad**2
            arrival = t + noise.proc_latency_s + abs(rng.normal(0, noise.proc_jitter_s))
            out.append(
                NodeFrame(
                    node_id=spec.node_id,
                    stamp=float(t + offsets.get(spec.node_id, 0.0)),
                    arrival=float(arrival),
                    pose=pose,
                    pose_cov=pose_cov,
                    score=score,
                )
            )
            t += period
    return out


def edge_frames(
    world: World,
    site=None,
    seed: int = 0,
    rate_hz: float = 10.0,
    clock_offsets_s: dict[str, float] | None = None,
    proc_latency_s: float = 0.03,
) -> list[NodeFrame]:
    """Node frames from the full simulated edge pipeline (EDGE's cores), cameras triggered together.

    The world's people get anthropometric bodies and a walking gait
    (`sim.skeleton`), every node's virtual cameras and LiDAR render them with the
    reference detector noise (`sim.detector_noise`, `sim.lidar`) and the node's
    pipeline (`edge_node.pipeline.EdgePipeline`, with LiDAR) estimates the
    poses; the frames carry the per-view Gaussians, so the CL fuses them by
    multi-view MLE. `arrival` = capture + `proc_latency_s`.
    """
    from edge_node.pipeline import EdgePipeline
    from schemas.config import load_site
    from sim.camera import VirtualCamera
    from sim.detector_noise import SimFrame, SimKeypointDetector
    from sim.lidar import SimLidar, hallway_rects
    from sim.skeleton import advance_phase, pose_joints, sample_bodies

    if site is None:
        from pathlib import Path

        site = load_site(Path(__file__).resolve().parent.parent / "deploy" / "site.toml")
    rng = np.random.default_rng(seed)
    offsets = clock_offsets_s or {}
    rects = hallway_rects(site.hallway)
    P = world.position.shape[1]
    body = sample_bodies(P, rng)
    phase = rng.uniform(0, 2 * np.pi, P)
    sensors = []
    for node in site.nodes:
        dets = [SimKeypointDetector(VirtualCamera(c), site.perception.sim_noise, rng) for c in node.cameras]
        lidar = SimLidar(node.lidar, rects, rng) if node.lidar is not None else None
        sensors.append((node, EdgePipeline(node, site.perception, rects), dets, lidar))
    out = []
    period = 1.0 / rate_hz
    t = float(world.t[0])
    while t <= world.t[-1]:
        pos, yaw = world.at(t)
        k = int(round((t - world.t[0]) / (world.t[1] - world.t[0])))
        speed = np.nan_to_num(np.linalg.norm(world.velocity[min(k, len(world.t) - 1)], axis=1))
        here = np.isfinite(pos[:, 0]) & np.isfinite(yaw)  # recorded people are absent (NaN) at times
        joints = pose_joints(np.where(here[:, None], pos, 0.0), np.where(here, yaw, 0.0), speed, phase, body)
        frame = SimFrame(joints=joints[here], person_id=np.flatnonzero(here).astype(np.int64),
                         stature=body.stature[here])
        for node, pipe, dets, lidar in sensors:
            d2 = [d.detect(frame, t) for d in dets]
            scan = lidar.scan(frame, t) if lidar is not None else None
            ef = pipe.process(d2, scan, use_lidar=True)
            out.append(NodeFrame.from_fields(ef, t + offsets.get(node.id, 0.0), t + proc_latency_s))
        phase = advance_phase(phase, speed, body, period)
        t += period
    return out


def delay_frames(frames: list[NodeFrame], delay_s: float, jitter_s: float, seed: int, nodes: set[str] | None = None) -> list[NodeFrame]:
    """Add `delay_s + N(0, jitter_s^2)` (total >= 0) to each frame's arrival (only `nodes`, if given)."""
    rng = np.random.default_rng(seed)
    out = []
    for f in frames:
        d = max(0.0, delay_s + rng.normal(0.0, jitter_s)) if jitter_s > 0 else delay_s
        if nodes is not None and f.node_id not in nodes:
            d = 0.0
        out.append(f.with_times(arrival=f.arrival + d))
    return out


@dataclass
class Score:
    tp: int = 0
    fp: int = 0
    fn: int = 0
    dist_sum: float = 0.0
    yaw_sum: float = 0.0
    n_match: int = 0

    def add(self, est: TrackSet, truth_pos: np.ndarray, truth_yaw: np.ndarray, radius: float = MATCH_RADIUS_M) -> None:
        E = est.state[:, :2]
        if E.shape[0] and truth_pos.shape[0]:
            D = np.linalg.norm(E[:, None] - truth_pos[None], axis=-1)
            r, c = linear_sum_assignment(np.where(D <= radius, D, 1e6))
            ok = D[r, c] <= radius
            r, c = r[ok], c[ok]
        else:
            r = c = np.zeros(0, int)
        self.tp += r.size
        self.fp += E.shape[0] - r.size
        self.fn += truth_pos.shape[0] - r.size
        if r.size:
            self.dist_sum += float(np.linalg.norm(E[r] - truth_pos[c], axis=1).sum())
            self.yaw_sum += float(np.abs(wrap_angle(est.state[r, 2] - truth_yaw[c])).sum())
            self.n_match += r.size

    def row(self) -> dict:
        f1 = 2 * self.tp / max(1, 2 * self.tp + self.fp + self.fn)
        return {
            "f1": round(f1, 4),
            "recall": round(self.tp / max(1, self.tp + self.fn), 4),
            "de_m": round(self.dist_sum / max(1, self.n_match), 4),
            "ae_deg": round(float(np.degrees(self.yaw_sum / max(1, self.n_match))), 3),
        }


def run_cl(
    frames: list[NodeFrame],
    world: World,
    mode: str,
    cfg: TrackerConfig,
    *,
    tick_hz: float = 20.0,
    warmup_s: float = 2.0,
    covered=None,
) -> Score:
    """Feed frames to a fresh CL of ``mode`` in arrival order on a simulated clock; score it at every tick."""
    cl = Tracker(cfg) if mode == "delay_aware" else BaselineFuser(cfg)
    return run_cl_with(cl, frames, world, tick_hz=tick_hz, warmup_s=warmup_s, covered=covered)


def _covered(pos: np.ndarray) -> np.ndarray:
    m = np.zeros(pos.shape[0], bool)
    for spec in NODES:
        m |= _in_region(pos, spec.region)
    return m


def bench_inputs(n_people: int, duration_s: float, seed: int, source: str) -> tuple[World, list[NodeFrame]]:
    """The walkers (world seed `seed`) and their undelayed node frames (seed + 1) from `source`."""
    world = simulate_world(n_people, duration_s, seed)
    frames = edge_frames(world, seed=seed + 1) if source == "edge" else synthetic_frames(world, seed=seed + 1)
    return world, frames


def jitter_s(delay_ms: float, jitter_frac: float = 0.2, jitter_ms: float | None = None) -> float:
    """The jitter sd (s) of a delay: `jitter_ms` if given, else `jitter_frac` of the delay."""
    return (jitter_ms if jitter_ms is not None else jitter_frac * delay_ms) / 1000.0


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
            s = run_cl(fr, world, mode, cfg, covered=_covered)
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


def run_cl_with(cl, frames, world, *, tick_hz: float = 20.0, warmup_s: float = 2.0, covered=_covered) -> Score:
    """Feed frames to a given CL object (to inspect it afterwards) in arrival order on a
    simulated clock; score its output at every tick, on the people ``covered(pos)``
    selects (None: everyone)."""
    order = sorted(frames, key=lambda f: f.arrival)
    score = Score()
    i = 0
    t = world.t[0]
    while t <= world.t[-1]:
        while i < len(order) and order[i].arrival <= t:
            cl.ingest(order[i])
            i += 1
        cl.step(t)
        out = cl.tracks_at(t, confirmed_only=True)
        out = out.select(out.track_class == 0)
        if t >= world.t[0] + warmup_s:
            pos, yaw = world.at(t)
            keep = covered(pos) if covered is not None else np.ones(pos.shape[0], bool)
            score.add(out, pos[keep], yaw[keep])
        t += 1.0 / tick_hz
    return score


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
                        if k < W or s[k][0] - s[k - W][0] > (W + 0.5) / rate_hz or not _covered(truth[b : b + 1])[0]:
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
                         "inside the hallway's coverage (bench.delay_recorded; e.g. sim/data/crowds/eth.csv)")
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
        from bench.delay_recorded import recorded_world
        from sim.ped_replay import ReplayFileError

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
