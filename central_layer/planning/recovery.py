"""Wedge recovery of the MPC planners (not in the paper).

The MPC sees 2 s ahead and may turn the wheels by only N_c * T_s * pi/24 = 7.5 deg within its
plan. A bed whose corner has come to a wall with its heading into it (after swerving round
people, or after a late turn at the end wall of the L) then has no feasible move that makes
progress within the horizon and stands still: a local minimum the MPC cannot leave by itself.

    stalled:   s(t) - s(t_a) < stuck_progress  for  t - t_a >= stuck_time   (t_a: last progress)
    wedged:    stalled, nobody within human_clear (or stalled for 3 stuck_time: a track that stays close,
               e.g. a ghost of the bed itself, must not hold it forever), and the footprint moved 0.3 m
               ahead along its heading comes closer to a wall than now and within wall_dist of it
               (corner margins in the free space; inner corners)
    recover:   reference pulled back along the route, s_k = max(s - k T_s v_b, s_stuck - b_n),
               b_n = backoff (1 + n), n = recoveries in a row that did not get past the place
               (stuck again within 0.5 m of the last s_stuck; at most 2: b <= 3 backoff),
               wheel-speed reference -v_b, reversing allowed, until s <= s_stuck - b_n + tol
               or timeout; then resume (t_a = t) at a creep, v_ref(s) <= v_b, until s > s_stuck + tol
               (the steering, rate-limited, gets time to follow the route past the wedge).

Pure: time is an argument.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.config.planning import RecoveryConfig
from schemas.geometry import HallwayGeometry, footprint_corners_body, rect_point_distance, to_world

# The pulled-back reference counts as reached this close (along the route) to its target [m].
_REACHED_TOL_M = 0.15
# Stuck again within this distance [m] of the last place: the last recovery did not get past it,
# back off further (at most _MAX_REPEATS more times backoff_m).
_SAME_PLACE_M = 0.5
_MAX_REPEATS = 2
# A heading this far into a wall (sin 5 deg) counts as pointing into it.
_MIN_INTO_WALL = np.sin(np.radians(5.0))


def wall_gap(hallway: HallwayGeometry, pose: np.ndarray, length: float, width: float) -> float:
    """Signed clearance [m] of the footprint at ``pose (3,)`` from the walls (negative = through a wall):
    min over its corners of the free-space margin max_r min(x - x0_r, x1_r - x, y - y0_r, y1_r - y)
    (rectangles r of the hallway), and over the inner (reflex) wall corners of their signed distance
    to the footprint's border."""
    corners = to_world(np.asarray(pose, float), footprint_corners_body(length, width))      # (4, 2)
    r = hallway.rects                                                                       # (S, 4)
    x, y = corners[:, None, 0], corners[:, None, 1]
    margin = np.minimum.reduce([x - r[:, 0], r[:, 1] - x, y - r[:, 2], r[:, 3] - y]).max(1)  # (4,)
    gap = float(margin.min())
    if len(hallway.inner_corners):
        gap = min(gap, float(rect_point_distance(pose, length, width, hallway.inner_corners).min()))
    return gap


def wedged(hallway: HallwayGeometry, pose: np.ndarray, length: float, width: float, wall_dist: float,
           probe: float = 0.3) -> bool:
    """The heading points into a wall that is close: the footprint moved ``probe`` metres ahead along
    its heading would have a gap below ``wall_dist`` and closer by more than probe sin(5 deg) than now
    (a bed yielding beside a wall, parallel to it, is not wedged)."""
    pose = np.asarray(pose, float)
    ahead = pose + probe * np.array([np.cos(pose[2]), np.sin(pose[2]), 0.0])
    g_ahead = wall_gap(hallway, ahead, length, width)
    return g_ahead < wall_dist and g_ahead < wall_gap(hallway, pose, length, width) - probe * _MIN_INTO_WALL


@dataclass
class RecoveryState:
    """active: backing out; s_target: route arc length the reference is pulled back to [m];
    started_t: when the recovery began [s]; s_stuck: arc length where the bed stuck [m] (the
    creep after the recovery lasts until it is passed)."""

    active: bool = False
    s_target: float = 0.0
    started_t: float = 0.0
    s_stuck: float = -np.inf


class WedgeRecovery:
    """Stall detector and pulled-back reference (see module docstring). ``update`` once per planner step."""

    def __init__(self, cfg: RecoveryConfig):
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.anchor: tuple[float, float] | None = None   # (t_a, s_a): last time progress was made
        self.state = RecoveryState()
        self.count = 0      # recoveries since reset
        self.repeats = 0    # of them in a row at the same place

    def stalled_for(self, t: float) -> float:
        """Seconds without route progress up to ``t`` (as of the last ``update``; 0 while disabled);
        callers check the (costlier) wedge geometry only once it reaches ``stuck_time_s``."""
        if not self.cfg.enabled or self.anchor is None:
            return 0.0
        return max(t - self.anchor[0], 0.0)

    def update(self, t: float, s: float, is_wedged: bool) -> bool:
        """Advance the detector at time ``t`` [s] with route progress ``s`` [m] and whether the
        footprint is wedged (``wedged``); True while recovering."""
        c = self.cfg
        if not c.enabled:
            return False
        st = self.state
        if st.active:
            if s <= st.s_target + _REACHED_TOL_M or t - st.started_t >= c.timeout_s:
                self.state = RecoveryState(s_stuck=st.s_stuck)
                self.anchor = (t, s)
                return False
            return True
        if self.anchor is None or s >= self.anchor[1] + c.stuck_progress_m or t < self.anchor[0]:
            self.anchor = (t, s)
            return False
        if t - self.anchor[0] >= c.stuck_time_s and is_wedged:
            self.repeats = min(self.repeats + 1, _MAX_REPEATS) if abs(s - st.s_stuck) <= _SAME_PLACE_M else 0
            self.state = RecoveryState(True, max(s - c.backoff_m * (1 + self.repeats), 0.0), t, s)
            self.count += 1
            return True
        return False

    def speed_cap(self, s: float) -> float | None:
        """Reference speed cap [m/s] while creeping past the place of the last wedge, else None."""
        return self.cfg.speed if s <= self.state.s_stuck + _REACHED_TOL_M else None

    def horizon(self, route, s: float, n: int, t_s: float):
        """Pulled-back reference: states ``(n, 3)`` at s_k = max(s - k T_s v_b, s_target), wheel-speed
        reference ``(n,)`` = -v_b, zero feed-forward steering ``(n, 2)``."""
        ss = np.maximum(s - t_s * self.cfg.speed * np.arange(1, n + 1), self.state.s_target)
        xy, psi, _ = route.at(ss)
        return np.concatenate([xy, psi[:, None]], 1), np.full(n, -self.cfg.speed), np.zeros((n, 2))
