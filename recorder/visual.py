"""Bus messages -> the visual channels, at bounded rates; used by the recorder
(written into the MCAP beside the raw channels) and by `sapcope view`
(served live). Time is an argument: ``t_ns`` of the message's arrival.

    viz = VisualChannels(site)
    for topic, t_ns, message in viz.on_message(msg, t_ns): ...   # foxglove messages

Topics (Foxglove schema, rate cap):

    /viz/site      SceneUpdate      hallway, node coverage, camera frustums (1 Hz)
    /viz/tracks    SceneUpdate      the central layer's tracks (every Tracks, <= 20 Hz)
    /viz/bed       SceneUpdate      the bed's footprint (<= 20 Hz)
    /tf            FrameTransforms  world -> bed (<= 20 Hz)
    /viz/plan      SceneUpdate      the MPC's predicted path (every PlanCommand, <= 20 Hz)
    /viz/truth     SceneUpdate      the sim's true people (<= 10 Hz)
    /viz/ps_field  Grid             personal-space field of the person tracks (1 Hz)
"""

from __future__ import annotations

from typing import Any

import numpy as np

from recorder import scene
from schemas.messages import Health, Message, PlanCommand, RobotState, Tracks, WorldTruth

RATE_HZ = {"/viz/site": 1.0, "/viz/tracks": 20.0, "/viz/bed": 20.0, "/tf": 20.0, "/viz/plan": 20.0,
           "/viz/truth": 10.0, "/viz/ps_field": 1.0}
TOPICS = tuple(RATE_HZ)


class VisualChannels:
    """Turns decoded bus messages into (topic, t_ns, foxglove message) items."""

    def __init__(self, site) -> None:
        self.site = site
        self._next: dict[str, int] = {}
        self._coverage: dict[str, str] = {}
        self._track_ids: set[str] = set()
        self._humans = np.zeros((0, 3))
        self.emitted = 0

    def _due(self, topic: str, t_ns: int) -> bool:
        if t_ns < self._next.get(topic, 0):
            return False
        self._next[topic] = t_ns + int(1e9 / RATE_HZ[topic])
        return True

    _TOPICS_OF = {"sapcope.Tracks": ("/viz/tracks", "/viz/ps_field"), "sapcope.RobotState": ("/viz/bed", "/tf"),
                  "sapcope.PlanCommand": ("/viz/plan",), "sapcope.WorldTruth": ("/viz/truth",)}

    def wants(self, schema: str, t_ns: int) -> bool:
        """Whether a message of ``schema`` arriving at ``t_ns`` would be drawn
        (so callers decode only those): Health always (it sets the coverage),
        the others when one of their topics is due. The field uses the latest
        tracks, so Tracks are wanted when the field is due too."""
        topics = self._TOPICS_OF.get(schema)
        if topics is None:
            return schema == "sapcope.Health"
        return any(t_ns >= self._next.get(topic, 0) for topic in topics)

    def on_message(self, msg: Message, t_ns: int) -> list[tuple[str, int, Any]]:
        from recorder import foxglove_msgs as fx

        out: list[tuple[str, int, Any]] = []
        if isinstance(msg, Tracks):
            person = (msg.track_class == Tracks.PERSON) & msg.confirmed
            self._humans = np.asarray(msg.state[person][:, :3], float)
            if self._due("/viz/tracks", t_ns):
                ents = scene.track_entities(msg.track_id, msg.track_class, msg.state, msg.confirmed,
                                            robot_class=Tracks.ROBOT)
                ids = {e.id for e in ents}
                out.append(("/viz/tracks", t_ns, fx.scene_update(ents, t_ns, sorted(self._track_ids - ids))))
                self._track_ids = ids
        elif isinstance(msg, RobotState):
            if self._due("/viz/bed", t_ns):
                robot = self.site.robot
                out.append(("/viz/bed", t_ns, fx.scene_update(
                    [scene.bed_entity(msg.pose, robot.length_m, robot.width_m, msg.mode)], t_ns)))
            if self._due("/tf", t_ns):
                out.append(("/tf", t_ns, fx.bed_transform(msg.pose, t_ns)))
        elif isinstance(msg, PlanCommand):
            if self._due("/viz/plan", t_ns):
                out.append(("/viz/plan", t_ns, fx.scene_update([scene.plan_entity(msg.x_pred)], t_ns)))
        elif isinstance(msg, WorldTruth):
            if self._due("/viz/truth", t_ns):
                out.append(("/viz/truth", t_ns, fx.scene_update([scene.truth_entity(msg.position)], t_ns)))
        elif isinstance(msg, Health) and msg.process == "central":
            self._coverage = {k[5:]: v for k, v in msg.detail.items() if k.startswith("node/")}
        out.extend(self.tick(t_ns))
        self.emitted += len(out)
        return out

    def tick(self, t_ns: int) -> list[tuple[str, int, Any]]:
        """The periodic channels (site, field) that are due at ``t_ns``."""
        from recorder import foxglove_msgs as fx

        out = []
        if self._due("/viz/site", t_ns):
            out.append(("/viz/site", t_ns, fx.scene_update(scene.site_entities(self.site, self._coverage), t_ns)))
        if self._due("/viz/ps_field", t_ns):
            out.append(("/viz/ps_field", t_ns, fx.field_grid_message(scene.field_grid(self.site, self._humans), t_ns)))
        return out
