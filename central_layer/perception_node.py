"""The central layer's perception loop pieces, between the bus and the cores.

`PerceptionLoop` owns the tracker (mode "delay_aware") or the baseline fuser
(mode "baseline"), turns received `NodeDetections` into `NodeFrame`s stamped
with their arrival time on the CL clock, keeps track of which nodes are
present (liveliness tokens and recent data), and builds the `Tracks` fields
at each publish tick. It holds no Zenoh objects: `central_layer.node` moves
messages in and out, so everything here can be driven by tests with a fake
clock.

Every NodeDetections and RobotState passes the plausibility screens of
`central_layer.plausibility` first (unknown node, capture stamp ahead of the
clock-offset bound or older than the tracker's history, people outside the
map or faster than a person walks, a robot state that jumps): a message that
fails is dropped, counted by reason in `rejected` (the Health message's
`rejected` map) and logged at most once per `plausibility.log_every_s`.

Nodes coming and going degrade coverage, never the process: a node whose
liveliness token disappears or that stays silent for `node_timeout_s` is
reported as gone (`coverage()`); its tracks coast and expire as usual; a
node that comes back is used again at once.
"""

from __future__ import annotations

import collections
import logging
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from central_layer.baseline import BaselineFuser
from central_layer.delay_compensation import corrected_stamp
from central_layer.frames import NodeFrame
from central_layer.plausibility import DetectionScreen, RobotStateScreen
from central_layer.tracker import Tracker, TrackSet, fusion_params
from schemas.bus import RateLimitedLog
from schemas.geometry import HallwayGeometry

log = logging.getLogger(__name__)
NS = 1_000_000_000
# Latency samples kept per node for the Health message's median (at 10 Hz: 20 s).
_LATENCY_SAMPLES = 200


def _s_to_ns(t: float) -> int:
    return max(0, int(round(float(t) * NS)))


@dataclass
class NodeStatus:
    """What the CL knows about one node."""

    alive: bool = False
    last_arrival: float = -np.inf
    last_capture: float = -np.inf
    frames: int = 0
    bad: int = 0
    latency: deque = field(default_factory=lambda: deque(maxlen=_LATENCY_SAMPLES))  # arrival - corrected capture (s)


class PerceptionLoop:
    """Tracker + node bookkeeping for `sapcope central` (see module docstring)."""

    def __init__(self, site, mode: str | None = None) -> None:
        self.site = site
        self.cfg = site.tracker
        self.central = site.central
        self.mode = mode or site.central.mode
        fusion = fusion_params(self.cfg, site.perception.mle)
        if self.mode == "delay_aware":
            self.cl: Tracker | BaselineFuser = Tracker(self.cfg, fusion)
        elif self.mode == "baseline":
            self.cl = BaselineFuser(self.cfg, fusion)
        else:
            raise ValueError(f"central.mode must be 'delay_aware' or 'baseline', got {self.mode!r}")
        # the clock offsets that map node stamps to the CL clock (none in the baseline mode, which ignores them)
        self.clock = self.cl.clock if isinstance(self.cl, Tracker) else None
        self.nodes: dict[str, NodeStatus] = {n.id: NodeStatus() for n in site.nodes}
        self.counters: dict[str, int] = {"detections": 0, "bad_frames": 0, "ticks": 0, "tick_errors": 0}
        self._had_token: set[str] = set()  # nodes whose liveliness token was ever seen
        hallway = HallwayGeometry.from_config(site.hallway)
        self.screen = DetectionScreen(self.nodes, hallway, site.plausibility, site.tracker)
        self.robot_screen = RobotStateScreen(hallway, site.plausibility, site.tracker, site.robot.v_max)
        self.rejected: collections.Counter[str] = collections.Counter()  # "detections/<reason>", "robot_state/<reason>"
        self._reject_log = RateLimitedLog("central plausibility", site.plausibility.log_every_s)

    def _reject(self, what: str, reason: str, detail: str) -> None:
        self.rejected[f"{what}/{reason}"] += 1
        self._reject_log.event(f"{what}/{reason}", f"{what} {reason}: {detail}", time.monotonic())

    # ---------------------------------------------------------------- input
    def on_detections(self, msg, arrival_s: float) -> bool:
        """Feed one decoded NodeDetections received at `arrival_s` (CL clock, s). False if it was unusable."""
        node = str(msg.node_id)
        stamp_s = float(msg.header.capture_ns) / NS
        points = (msg.joints[msg.joints_valid], msg.view_mean[msg.view_valid], msg.lidar_mean[msg.lidar_valid])
        covs = (msg.pose_cov, msg.robot_pose_cov, msg.view_cov[msg.view_valid], msg.lidar_cov[msg.lidar_valid])
        verdict = self.screen.check(node, stamp_s, float(arrival_s), pose=msg.pose, robot_pose=msg.robot_pose,
                                    points=points, covariances=covs)
        if verdict.reason is not None:
            self._reject("detections", verdict.reason, f"node {node!r} stamp {stamp_s - float(arrival_s):+.3f} s "
                         f"{self.screen.detail}")
            return False
        for reason, n in verdict.dropped.items():  # single implausible people: not a rejected message
            self.counters[f"people_dropped_{reason}"] = self.counters.get(f"people_dropped_{reason}", 0) + n
        st = self.nodes.setdefault(node, NodeStatus())
        try:
            frame = NodeFrame.from_message(msg, arrival_s)
            if not verdict.keep.all():
                frame = frame.select_people(verdict.keep)
        except (ValueError, IndexError, TypeError) as exc:  # shapes the codec accepted but the CL cannot use
            st.bad += 1
            self.counters["bad_frames"] += 1
            log.warning("unusable detections from %s: %s", msg.node_id, exc)
            return False
        self.cl.ingest(frame)
        st.last_arrival = float(arrival_s)
        st.last_capture = frame.stamp
        corrected = corrected_stamp(self.clock, frame.node_id, frame.stamp)
        st.latency.append(float(arrival_s) - corrected)
        st.frames += 1
        self.counters["detections"] += 1
        return True

    def on_alive(self, name: str, alive: bool) -> None:
        """Liveliness change of a process ("edge/isn1", ...): edge nodes only."""
        process, _, source = name.partition("/")
        if process != "edge" or not source:
            return
        if source not in self.screen.node_ids:  # a node the site does not have: not part of the coverage
            if alive:
                self._reject("alive", "unknown_node", f"liveliness token of {name!r}")
            return
        st = self.nodes.setdefault(source, NodeStatus())
        if alive:
            self._had_token.add(source)
        if st.alive != alive:
            log.info("node %s %s", source, "came" if alive else "went")
        st.alive = alive

    def on_robot_state(self, msg, arrival_s: float) -> bool:
        """True if the RobotState received at `arrival_s` (CL clock, s) is believed (screened, see module doc)."""
        reason = self.robot_screen.check(np.asarray(msg.pose, float), float(msg.stamp_ns) / NS, float(arrival_s))
        if reason is not None:
            self._reject("robot_state", reason, f"pose {np.round(np.asarray(msg.pose[:2], float), 2).tolist()}")
            return False
        return True

    # --------------------------------------------------------------- output
    def coverage(self, t_now: float) -> dict[str, str]:
        """Per node: "ok" (alive and sending), "silent" (alive, no data for node_timeout_s), "gone"."""
        out = {}
        for n, st in sorted(self.nodes.items()):
            recent = t_now - st.last_arrival <= self.central.node_timeout_s
            out[n] = "ok" if recent else ("silent" if st.alive else "gone")
        return out

    def live_nodes(self, t_now: float) -> set[str]:
        """Nodes whose view counts now: data within node_timeout_s, and the liveliness token present
        (a node whose token was never seen, e.g. detections replayed from a recording, counts by
        its data alone; a killed one is then lost after node_timeout_s instead of at once)."""
        return {n for n, st in self.nodes.items()
                if t_now - st.last_arrival <= self.central.node_timeout_s and (st.alive or n not in self._had_token)}

    def tick(self, t_now: float) -> TrackSet:
        """Process what arrived and return the tracks extrapolated to `t_now` (CL clock, s)."""
        self.counters["ticks"] += 1
        self.cl.step(t_now)
        return self.cl.tracks_at(t_now)

    def tracks_fields(self, ts: TrackSet) -> dict:
        """Fields of a `schemas.messages.Tracks` (without header) from a TrackSet."""
        return dict(
            stamp_ns=_s_to_ns(ts.stamp),
            track_id=ts.track_id.astype(np.int64),
            track_class=ts.track_class.astype(np.uint8),
            state=np.nan_to_num(ts.state.astype(np.float64)),
            cov=np.nan_to_num(ts.cov.astype(np.float64)),
            confirmed=ts.confirmed.astype(bool),
            last_update_ns=np.array([_s_to_ns(t) for t in ts.last_update], np.int64),
            mode=self.mode,
        )

    @staticmethod
    def humans(ts: TrackSet) -> np.ndarray:
        """Confirmed person states (H, 5) for the planner."""
        m = ts.confirmed & (ts.track_class == 0)
        return ts.state[m]

    def oldest_capture(self, t_now: float) -> float | None:
        """Capture time (CL clock, s) of the oldest data the current tracks rest on: over the nodes
        that are sending (arrival within node_timeout_s), the oldest of their newest frames. None if
        no node is sending."""
        caps = []
        for n, st in self.nodes.items():
            if t_now - st.last_arrival <= self.central.node_timeout_s:
                caps.append(corrected_stamp(self.clock, n, st.last_capture))
        return min(caps) if caps else None

    def newest_capture(self) -> float | None:
        """Capture time (CL clock, s) of the newest frame received from any node, None if none yet
        (what tracks rest on when no node is sending any more)."""
        caps = [corrected_stamp(self.clock, n, st.last_capture) for n, st in self.nodes.items() if st.frames]
        return max(caps) if caps else None

    def all_sending_since(self, t_s: float, t_now: float) -> bool:
        """True if every node that is sending (arrival within node_timeout_s)
        delivered a frame after ``t_s``, and at least one node is sending."""
        sending = [st for st in self.nodes.values() if t_now - st.last_arrival <= self.central.node_timeout_s]
        return bool(sending) and all(st.last_arrival > t_s for st in sending)

    def health_detail(self, t_now: float) -> dict[str, str]:
        d = {f"node/{n}": s for n, s in self.coverage(t_now).items()}
        d["mode"] = self.mode
        for n, st in self.nodes.items():
            if st.latency:
                d[f"latency_ms_p50/{n}"] = f"{1000.0 * float(np.median(np.fromiter(st.latency, float))):.1f}"
        if self.clock is not None:
            for n, o in self.clock.offsets().items():
                d[f"clock_offset_ms/{n}"] = f"{1000.0 * o:.1f}"
        return d

    def health_counters(self) -> dict[str, int]:
        c = dict(self.counters)
        c.update({f"cl_{k}": int(v) for k, v in self.cl.counters.items()})
        return c


def person_position_std(ts) -> np.ndarray:
    """Position standard deviation [m] of the planner's people (confirmed PERSON tracks, the rows of
    ``PerceptionLoop.humans``): sqrt of the larger of the track's x and y variances. ``(H,)``."""
    m = ts.confirmed & (ts.track_class == 0)
    cov = np.asarray(ts.cov, float)[m]
    return np.sqrt(np.maximum(np.maximum(cov[:, 0, 0], cov[:, 1, 1]), 0.0)) if len(cov) else np.zeros(0)
