"""Simulated people as the planner sees them through the central layer's perception.

`PerceivedPeople` wraps a simulation of the true people (`sim.pedestrians.PedestrianSim`, ...)
for the planning benches' closed loop (`bench.closed_loop`): while the people walk, each node
of `sim.node_detections.NODES` captures them at its camera rate (own random phase) with the
node-level detection model (`sim.node_detections.node_frame`: the edge node's measured
accuracy, misses, false detections, yaw flips, 30 +- 5 ms edge processing), every frame is
delayed by the network delay model (`delay + N(0, jitter^2)`, clipped at >= 0, so frames can
arrive out of order), and the frames that have arrived are fed to the central layer's
perception (`central_layer.perception_node.PerceptionLoop` of the site: the delay-aware
tracker with its fusion, association, IMM and out-of-order re-filtering, as `sapcope central`
builds it). `observe()` is what the planner of `sapcope central` gets at that time: the
confirmed person tracks extrapolated to it (`PerceptionLoop.humans`) and their position sd.
`truth()` stays the true people (what the bench records and scores).

With ``edge`` (an `sim.edge_frames.EdgeNodes` of the site) the frames come instead from the full
simulated edge pipeline every edge node in sim mode runs (virtual cameras, simulated detector,
LiDAR, back-projection, pose MLE, yaw): the site's nodes capture together at the camera rate
(one random phase), each frame arrives after the edge processing latency plus the network delay.

Not modelled here: the wire (frames go to the tracker as `NodeFrame`s, so the plausibility
screens of `PerceptionLoop.on_detections` and the codec are not in the loop), and the bed
itself as a detection (the planner is given the bed's true pose, as the bench always did).
"""

from __future__ import annotations

import numpy as np

from central_layer.frames import PERSON, NodeFrame
from central_layer.perception_node import PerceptionLoop, person_position_std
from sim.edge_frames import EdgeNodes
from sim.node_detections import NODES, NodeSpec, NoiseModel, node_frame

# Capture times within this of a plant step (s) fall on it (float round-off of the step sum).
_STEP_EPS_S = 1e-9


class PerceivedPeople:
    """The people of ``people`` seen through simulated nodes, the network and ``loop`` (see module docstring).

    ``delay_s``, ``jitter_s``: the network delay's mean and sd [s]; ``seed``: the nodes' phases,
    their detection noise and the delays; ``edge``: the site's nodes through the edge pipeline
    instead of the node-level model of ``nodes`` (see module docstring)."""

    def __init__(self, people, loop: PerceptionLoop, *, delay_s: float, jitter_s: float, seed: int,
                 nodes: tuple[NodeSpec, ...] = NODES, noise: NoiseModel = NoiseModel(),
                 edge: EdgeNodes | None = None) -> None:
        self.people = people
        self.loop = loop
        self.nodes = nodes
        self.noise = noise
        self.delay_s = float(delay_s)
        self.jitter_s = float(jitter_s)
        self.rng = np.random.default_rng(seed)
        self.period_s = 1.0 / noise.rate_hz
        self.next_capture = {n.node_id: float(self.rng.uniform(0.0, self.period_s)) for n in nodes}
        self.edge = edge
        # the edge nodes' common capture phase (drawn only with edge: the node-level stream stays as it was)
        self.next_edge_capture = float(self.rng.uniform(0.0, self.period_s)) if edge is not None else 0.0
        self.t = 0.0
        self.pending: list[NodeFrame] = []  # captured, not yet arrived at the central layer
        self._seen_at: float | None = None
        self._seen: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.frames_sent = 0

    def step(self, dt: float, robot_pose=None, robot_size=(2.6, 1.0), robot_velocity=None) -> None:
        """Advance the true people by ``dt`` [s], then let every node whose capture time has come capture."""
        self.people.step(dt, robot_pose, robot_size, robot_velocity)
        self.t += dt
        ids, st = self.people.observe()
        if self.edge is not None:
            self._edge_capture(ids, st, dt)
            return
        for spec in self.nodes:
            if self.next_capture[spec.node_id] > self.t + _STEP_EPS_S:
                continue
            while self.next_capture[spec.node_id] <= self.t + _STEP_EPS_S:
                self.next_capture[spec.node_id] += self.period_s
            frame = node_frame(spec, self.t, st[:, :2], st[:, 2], self.noise, self.rng)
            self._send(frame)

    def _edge_capture(self, ids: np.ndarray, st: np.ndarray, dt: float) -> None:
        """The site's nodes through the edge pipeline, when their (common) capture time has come."""
        P = self.edge.n_people
        if ids.size and (ids.min() < 0 or ids.max() >= P):
            raise ValueError(f"person ids {ids.min()}..{ids.max()} outside the edge nodes' {P} bodies")
        here = np.zeros(P, bool)
        here[ids] = True
        pos, yaw, speed = np.zeros((P, 2)), np.zeros(P), np.zeros(P)
        pos[ids], yaw[ids], speed[ids] = st[:, :2], st[:, 2], st[:, 3]
        self.edge.walk(speed, dt)
        if self.next_edge_capture > self.t + _STEP_EPS_S:
            return
        while self.next_edge_capture <= self.t + _STEP_EPS_S:
            self.next_edge_capture += self.period_s
        for _, ef in self.edge.capture(self.t, pos, yaw, speed, here):
            self._send(NodeFrame.from_fields(ef, self.t, self.t + self.noise.proc_latency_s))

    def _send(self, frame: NodeFrame) -> None:
        """Put a captured frame on the simulated network: it arrives after the delay model's delay."""
        d = max(0.0, self.delay_s + self.rng.normal(0.0, self.jitter_s)) if self.jitter_s > 0 else self.delay_s
        self.pending.append(frame.with_times(arrival=frame.arrival + d))
        self.frames_sent += 1

    def _update(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Feed what has arrived by now (in arrival order), tick the perception, read the planner's people."""
        if self._seen_at != self.t:
            arrived = sorted((f for f in self.pending if f.arrival <= self.t), key=lambda f: f.arrival)
            self.pending = [f for f in self.pending if f.arrival > self.t]
            for f in arrived:
                self.loop.cl.ingest(f)
            ts = self.loop.tick(self.t)
            m = ts.confirmed & (ts.track_class == PERSON)
            self._seen = (ts.track_id[m].astype(np.int64), self.loop.humans(ts), person_position_std(ts))
            self._seen_at = self.t
        return self._seen

    def observe(self):
        """Confirmed person tracks at the current time: (track ids (H,), states (H, 5) [x, y, yaw, v, omega])."""
        ids, hs, _ = self._update()
        return ids, hs

    def position_std(self) -> np.ndarray:
        """Position sd [m] (H,) of the people of the last ``observe()``."""
        return self._update()[2]

    def truth(self):
        """The true people (ids (H,), states (H, 5))."""
        return self.people.observe()
