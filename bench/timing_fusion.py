"""`sapcope bench timing` rows for the central layer: component "fusion_tracking", case "4n10p".

One case = one instant of 4 nodes x 10 people (every person seen by every
node's two cameras, 8 views each) through the delay-aware tracker: cross-node
association, the multi-view MLE of all 10 people (edge solver, warm start
from the nodes' refined skeletons), and the EKF/IMM predict + update of 10
confirmed tracks. The input frames (`central_layer.warmup.synthetic_frames`,
the central layer's own warm-up frames) are synthetic but shaped like the edge
node's: per view and joint a Gaussian elongated along the camera ray (0.5 m
along, 0.03 m across), the node's refined skeleton 2 cm off the truth.
Reference: the same step with the MLE replaced by the planar information
fusion of the nodes' positions (what remains without the solver). The nodes'
clocks agree here, so the tracker runs without online clock-offset estimation
(`estimate_clock_offsets = false`; with it a step costs about 0.3 ms more).
"""

from __future__ import annotations

import time

import numpy as np

from central_layer.tracker import Tracker
from central_layer.warmup import N_NODES, N_PEOPLE, synthetic_frames
from schemas.config.tracking import TrackerConfig


def measure(reps: int, seed: int = 0, multiview: bool = True) -> list[float]:
    """Times (ms) of `reps` tracker steps, each fusing one 4-node x 10-person instant.

    multiview=False replaces the multi-view MLE by the planar information fusion (for comparison)."""
    from central_layer.tracker import fusion_params

    rng = np.random.default_rng(seed)
    cfg = TrackerConfig(estimate_clock_offsets=False)
    tr = Tracker(cfg, fusion_params(cfg, multiview=multiview))
    p0 = np.stack([np.linspace(1.0, 14.0, N_PEOPLE), np.tile([-0.8, 0.8], N_PEOPLE // 2)], -1)
    vel = np.stack([np.where(np.arange(N_PEOPLE) % 2 == 0, 1.2, -1.2), np.zeros(N_PEOPLE)], -1)
    yaw = np.arctan2(vel[:, 1], vel[:, 0])
    dt = 0.1
    warm = 5
    inputs = [synthetic_frames(k * dt, p0 + vel * k * dt, yaw, rng) for k in range(warm + reps)]
    for k in range(warm):
        for f in inputs[k]:
            tr.ingest(f)
        tr.step(k * dt + 0.01)
    times = []
    for k in range(warm, warm + reps):
        t0 = time.perf_counter()
        for f in inputs[k]:
            tr.ingest(f)
        tr.step(k * dt + 0.01)
        times.append(1000.0 * (time.perf_counter() - t0))
    return times


def rows(quick: bool = False) -> list[dict]:
    """fusion_tracking 4n10p (association + multi-view MLE + EKF); its reference field reports the
    same step with the MLE replaced by planar information fusion ("planar_fusion"), for scale."""
    n = 20 if quick else 200
    t = measure(n)
    t_planar = measure(n, multiview=False)
    return [
        {
            "component": "fusion_tracking",
            "case": f"{N_NODES}n{N_PEOPLE}p",
            "ms_p50": float(np.percentile(t, 50)),
            "ms_p99": float(np.percentile(t, 99)),
            "reference": "planar_fusion",
            "reference_ms_p50": float(np.percentile(t_planar, 50)),
        }
    ]
