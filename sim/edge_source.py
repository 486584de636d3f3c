"""The simulated frame source of an edge node: its cameras and LiDAR rendered from WorldTruth.

Plugged into `edge_node.node` by the `sapcope edge` command when the site says
`perception.detector.backend = "sim"` (the edge node itself never imports the
simulator). Each `next()` takes the newest WorldTruth received on the bus; if
it is the one already used (or none yet) the cameras that were "ok" become
"stalled" and there is no frame set. Otherwise every camera's simulated
detector (`sim.detector_noise.SimKeypointDetector`, the reference noise model)
and the LiDAR (`sim.lidar.SimLidar`) see the truth at its stamp, and the frame
set's capture stamp is the truth's stamp.

All noise comes from one generator seeded with the node's seed, drawn camera
by camera in config order, then the LiDAR (the draw order of every run).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from edge_node.sources import FrameSet
from schemas import keys
from schemas.config.sensors import NodeConfig
from schemas.config.site import SiteConfig
from schemas.geometry import hallway_rects
from schemas.messages import WorldTruth
from sim.camera import VirtualCamera
from sim.detector_noise import SimFrame, SimKeypointDetector
from sim.lidar import SimLidar

NS_TO_S = 1e-9


class SimFrameSource:
    """`edge_node.sources.FrameSource` over the simulated world (see module docstring)."""

    def __init__(self, site: SiteConfig, node: NodeConfig, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.site_id = site.site
        self.dets = [SimKeypointDetector(VirtualCamera(c), site.perception.sim_noise, rng) for c in node.cameras]
        self.lidar = SimLidar(node.lidar, hallway_rects(site.hallway), rng) if node.lidar else None
        self.status: dict[str, str] = {c.id: "starting" for c in node.cameras}
        self.counters: dict[str, int] = {}
        self._truth_sub = None
        self._last_ns = -1

    def start(self, bus: Any) -> None:
        self._truth_sub = bus.subscriber(keys.truth(self.site_id), WorldTruth)

    def next(self) -> FrameSet | None:
        truth = self._truth_sub.latest()
        if truth is None or truth.stamp_ns == self._last_ns:
            for k in self.status:
                if self.status[k] == "ok":
                    self.status[k] = "stalled"
            return None
        self._last_ns = truth.stamp_ns
        frame = sim_frame(truth)
        t = truth.stamp_ns * NS_TO_S
        dets = []
        for det in self.dets:
            try:
                dets.append(det.detect(frame, t))
                self.status[det.camera.id] = "ok"
            except Exception as exc:  # noqa: BLE001 - one camera failing must not stop the node
                dets.append(None)
                self.status[det.camera.id] = f"failed: {type(exc).__name__}"
        scan = self.lidar.scan(frame, t) if self.lidar is not None else None
        return FrameSet(dets, scan, truth.stamp_ns)

    def close(self) -> None:
        """Nothing to release (the subscription ends with the node's bus)."""


def sim_frame(truth: WorldTruth) -> SimFrame:
    """What the simulated sensors see of one WorldTruth (no robot when its size is zero)."""
    pose = np.asarray(truth.robot_pose)
    size = np.asarray(truth.robot_size)
    return SimFrame(np.asarray(truth.joints), np.asarray(truth.person_id), np.asarray(truth.stature_m),
                    pose if size.any() else None, size if size.any() else None)


def sim_source(site: SiteConfig, node: NodeConfig, seed: int) -> SimFrameSource:
    """The `edge_node.sources.SourceFactory` of a simulated node."""
    return SimFrameSource(site, node, seed)
