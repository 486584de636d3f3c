"""Simulated node detections of a `sim.truth_world.World`, and the network delay on them.

Two sources of `central_layer.frames.NodeFrame`s, both driven by the truth:

- `synthetic_frames` / `node_frame` (node level, stated plainly: the edge node's measured
  accuracy, not its camera pipeline), the noise model `NoiseModel`: anisotropic position
  noise (larger along the viewing ray, growing with distance from the node), torso-yaw
  noise with front/back flips, 3 % missed people, false detections, camera rate 10 Hz
  with an independent phase per node, edge processing latency 30 +- 5 ms. The two nodes
  `NODES` cover the L-shaped hallway (corridor A and the junction with corridor B).
- `sim.edge_frames.edge_frames`: the full simulated edge pipeline (the same `edge_node.pipeline.EdgePipeline`
  the edge process runs, on simulated camera keypoints and LiDAR of the site's nodes).

Delay model (`delay_frames`): per message `delay = d + jitter`, jitter ~ N(0, j^2), the
total clipped at >= 0 (messages can arrive out of order); `jitter_s` gives j as a fraction
of d (the paper's 20 %) or a fixed value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from central_layer.frames import NodeFrame
from schemas.geometry import wrap_angle
from sim.truth_world import World

# Position covariance (m^2, isotropic) a false detection reports: the edge node's
# typical reported sd (8 cm) for a real person.
FALSE_DETECTION_VAR_M2 = 0.08**2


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


def in_region(p: np.ndarray, r: tuple[float, float, float, float]) -> np.ndarray:
    """Which points p (P, 2) lie in the box r = [x0, x1, y0, y1] (P,) bool."""
    return (p[:, 0] >= r[0]) & (p[:, 0] <= r[1]) & (p[:, 1] >= r[2]) & (p[:, 1] <= r[3])


def covered(pos: np.ndarray) -> np.ndarray:
    """Which positions (P, 2) some node of `NODES` covers (P,) bool."""
    m = np.zeros(pos.shape[0], bool)
    for spec in NODES:
        m |= in_region(pos, spec.region)
    return m


def node_frame(spec: NodeSpec, t: float, pos: np.ndarray, yaw: np.ndarray, noise: NoiseModel,
               rng: np.random.Generator, stamp_offset_s: float = 0.0) -> NodeFrame:
    """One node-level frame of node `spec` captured at t of the true people pos (P, 2), yaw (P,).

    The covariance of a person at horizontal range r along the unit ray e (n its normal):

        C = s_al^2 e e^T + s_ac^2 n n^T,   s_al = sigma_along + sigma_along_per_m r

    `stamp` = t + `stamp_offset_s` (the node's clock), `arrival` = t + processing latency
    (true clock). Draws from `rng` in a fixed order (the frame's misses, noise, flips,
    scores, false detections, latency).
    """
    seen = in_region(pos, spec.region) & (rng.random(pos.shape[0]) >= noise.miss_prob)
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
        C = np.concatenate([C, np.broadcast_to(np.eye(2) * FALSE_DETECTION_VAR_M2, (nf, 2, 2))])
        y = np.concatenate([y, rng.uniform(-np.pi, np.pi, nf)])
        score = np.concatenate([score, rng.uniform(0.3, 0.6, nf)])
    K = meas.shape[0]
    pose = np.concatenate([meas, wrap_angle(y)[:, None]], axis=1)
    pose_cov = np.zeros((K, 3, 3))
    pose_cov[:, :2, :2] = C
    pose_cov[:, 2, 2] = noise.yaw_sigma_rad**2
    arrival = t + noise.proc_latency_s + abs(rng.normal(0, noise.proc_jitter_s))
    return NodeFrame(node_id=spec.node_id, stamp=float(t + stamp_offset_s), arrival=float(arrival),
                     pose=pose, pose_cov=pose_cov, score=score)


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
            out.append(node_frame(spec, t, pos, yaw, noise, rng, offsets.get(spec.node_id, 0.0)))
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


def jitter_s(delay_ms: float, jitter_frac: float = 0.2, jitter_ms: float | None = None) -> float:
    """The jitter sd (s) of a delay: `jitter_ms` if given, else `jitter_frac` of the delay."""
    return (jitter_ms if jitter_ms is not None else jitter_frac * delay_ms) / 1000.0
