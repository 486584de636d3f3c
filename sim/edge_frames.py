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


class EdgeNodes:
    """Every node of ``site`` as the edge node in sim mode runs it: virtual cameras with the
    reference detector noise (`sim.detector_noise`), the node's LiDAR (`sim.lidar`) and its
    pipeline (`edge_node.pipeline.EdgePipeline`, with LiDAR), rendering people of P
    anthropometric bodies (`sim.skeleton`) with a walking gait.

    ``rng`` draws the bodies, the gait phases, then every camera's and LiDAR's noise, in that
    order (the order `edge_frames` has always drawn them in).
    """

    def __init__(self, site, n_people: int, rng: np.random.Generator) -> None:
        rects = hallway_rects(site.hallway)
        self.n_people = int(n_people)
        self.body = sample_bodies(self.n_people, rng)
        self.phase = rng.uniform(0, 2 * np.pi, self.n_people)
        self.sensors = []
        for node in site.nodes:
            dets = [SimKeypointDetector(VirtualCamera(c), site.perception.sim_noise, rng) for c in node.cameras]
            lidar = SimLidar(node.lidar, rects, rng) if node.lidar is not None else None
            self.sensors.append((node, EdgePipeline(node, site.perception, rects), dets, lidar))

    def capture(self, t: float, pos: np.ndarray, yaw: np.ndarray, speed: np.ndarray,
                here: np.ndarray) -> list[tuple[str, object]]:
        """Every node's frame of the people at time ``t`` [s]: ``pos`` (P, 2), ``yaw`` (P,), ``speed``
        (P,) of all P people, ``here`` (P,) bool the ones present -> [(node id, EdgeFrame)], in
        the site's node order (cameras triggered together)."""
        joints = pose_joints(np.where(here[:, None], pos, 0.0), np.where(here, yaw, 0.0), speed, self.phase,
                             self.body)
        frame = SimFrame(joints=joints[here], person_id=np.flatnonzero(here).astype(np.int64),
                         stature=self.body.stature[here])
        out = []
        for node, pipe, dets, lidar in self.sensors:
            d2 = [d.detect(frame, t) for d in dets]
            scan = lidar.scan(frame, t) if lidar is not None else None
            out.append((node.id, pipe.process(d2, scan, use_lidar=True)))
        return out

    def walk(self, speed: np.ndarray, dt: float) -> None:
        """Advance the gait phases by ``dt`` [s] at ``speed`` (P,) [m/s]."""
        self.phase = advance_phase(self.phase, speed, self.body, dt)


def edge_frames(
    world: World,
    site=None,
    seed: int = 0,
    rate_hz: float = 10.0,
    clock_offsets_s: dict[str, float] | None = None,
    proc_latency_s: float = 0.03,
) -> list[NodeFrame]:
    """Node frames from the full simulated edge pipeline (`EdgeNodes`), cameras triggered together.

    The frames carry the per-view Gaussians, so the CL fuses them by multi-view MLE.
    `arrival` = capture + `proc_latency_s`.
    """
    if site is None:
        site = load_site(DEFAULT_SITE)
    offsets = clock_offsets_s or {}
    nodes = EdgeNodes(site, world.position.shape[1], np.random.default_rng(seed))
    out = []
    period = 1.0 / rate_hz
    t = float(world.t[0])
    while t <= world.t[-1]:
        pos, yaw = world.at(t)
        k = int(round((t - world.t[0]) / (world.t[1] - world.t[0])))
        speed = np.nan_to_num(np.linalg.norm(world.velocity[min(k, len(world.t) - 1)], axis=1))
        here = np.isfinite(pos[:, 0]) & np.isfinite(yaw)  # recorded people are absent (NaN) at times
        for node_id, ef in nodes.capture(t, pos, yaw, speed, here):
            out.append(NodeFrame.from_fields(ef, t + offsets.get(node_id, 0.0), t + proc_latency_s))
        nodes.walk(speed, period)
        t += period
    return out
