"""Node frames of a `sim.truth_world.World` from the full simulated edge pipeline.

The node-level alternative (a noise model instead of cameras) is `sim.node_detections`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from central_layer.frames import NodeFrame
from edge_node.pipeline import EdgePipeline
from schemas.config import load_site
from schemas.geometry import hallway_rects
from sim.camera import VirtualCamera
from sim.detector_noise import SimFrame, SimKeypointDetector
from sim.lidar import SimLidar
from sim.skeleton import advance_phase, pose_joints, sample_bodies
from sim.truth_world import World

DEFAULT_SITE = Path(__file__).resolve().parent.parent / "deploy" / "site.toml"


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
    if site is None:
        site = load_site(DEFAULT_SITE)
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
