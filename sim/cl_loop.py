"""The central layer's trackers driven on a simulated clock by simulated node frames, scored.

Frames are fed in arrival order; at every tick t (`tick_hz`) the tracker steps to t and its
confirmed person tracks at t are scored (`central_layer.track_score.Score`) against the truth
at t (`sim.truth_world.World.at`) after a warm-up.
"""

from __future__ import annotations

import numpy as np

from central_layer.baseline import BaselineFuser
from central_layer.frames import PERSON, NodeFrame
from central_layer.track_score import Score
from central_layer.tracker import Tracker
from schemas.config.tracking import TrackerConfig
from sim.node_detections import covered as _covered
from sim.truth_world import World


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
        out = out.select(out.track_class == PERSON)
        if t >= world.t[0] + warmup_s:
            pos, yaw = world.at(t)
            keep = covered(pos) if covered is not None else np.ones(pos.shape[0], bool)
            score.add(out, pos[keep], yaw[keep])
        t += 1.0 / tick_hz
    return score
