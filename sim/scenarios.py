"""The paper's three hallway scenarios (2, 4 and 6 participants).

The bed starts at (1.5, 0, yaw 0) in corridor A, drives straight to goal 1
(14.25, 0) in the junction and turns left into corridor B to goal 2 (14.25, 8.5).
Participants:
  2p  two people walking towards the bed along the straight part;
  4p  + one crossing the bed's path diagonally in the straight part, one coming
        down corridor B around the corner into A while the bed reaches the turn;
  6p  + one cutting the corner from A into B ahead of the turning bed, one
        coming down corridor B towards the bed after its turn.
Each run (seed) varies start points (+-0.2 m), waypoints (+-0.15 m), desired
speeds (0.9-1.3 m/s) and start times (+-1 s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.geometry import HallwayGeometry
from sim.pedestrians import PedestrianParams, PedestrianSim

ROBOT_START = np.array([1.5, 0.0, 0.0])
GOAL_1 = np.array([14.25, 0.0])
GOAL_2 = np.array([14.25, 8.5])

# (start, waypoints, nominal start time)
_PEOPLE = [
    ((12.0, 0.6), [(0.8, 1.1)], 0.0),
    ((15.0, -0.6), [(0.8, -1.1)], 2.0),
    ((9.5, -1.3), [(6.5, 1.1), (0.8, 1.1)], 3.0),
    ((14.6, 9.6), [(14.4, 1.2), (0.8, 0.0)], 13.0),
    ((10.5, 1.3), [(13.4, 1.0), (13.4, 9.2)], 15.0),
    ((13.8, 9.6), [(13.9, 2.5), (0.8, -0.5)], 40.0),
]
_COUNT = {"2p": 2, "4p": 4, "6p": 6}


@dataclass
class Scenario:
    """A planning scenario: robot start ``(3,)``, robot waypoints [start, goal 1, goal 2] ``(3, 2)``,
    people starts ``(P, 2)``, routes (list of ``(W_i, 2)``), desired speeds ``(P,)``, start times ``(P,)``."""

    name: str
    seed: int
    robot_start: np.ndarray
    robot_waypoints: np.ndarray
    starts: np.ndarray
    routes: list
    speeds: np.ndarray
    start_times: np.ndarray
    time_limit_s: float = 90.0

    @property
    def goals(self) -> np.ndarray:
        return self.robot_waypoints[1:]

    def pedestrians(self, hallway: HallwayGeometry, params: PedestrianParams | None = None) -> PedestrianSim:
        return PedestrianSim(self.starts, self.routes, self.speeds, self.start_times, hallway, params, seed=self.seed)


def scenario(name: str, seed: int = 0) -> Scenario:
    """Built-in scenario ``"2p"|"4p"|"6p"`` with seeded per-run variation."""
    if name not in _COUNT:
        raise ValueError(f"unknown scenario {name!r}; built-in scenarios are {', '.join(_COUNT)}")
    rng = np.random.default_rng([int(seed), _COUNT[name]])
    people = _PEOPLE[: _COUNT[name]]
    starts = np.array([p[0] for p in people]) + rng.uniform(-0.2, 0.2, (len(people), 2))
    routes = [np.array(p[1]) + rng.uniform(-0.15, 0.15, (len(p[1]), 2)) for p in people]
    speeds = rng.uniform(0.9, 1.3, len(people))
    times = np.maximum(np.array([p[2] for p in people]) + rng.uniform(-1.0, 1.0, len(people)), 0.0)
    return Scenario(name=name, seed=int(seed), robot_start=ROBOT_START.copy(),
                    robot_waypoints=np.stack([ROBOT_START[:2], GOAL_1, GOAL_2]), starts=starts, routes=routes,
                    speeds=speeds, start_times=times)
