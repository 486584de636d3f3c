"""Plausibility at the door: what a decoded message may mean before it is believed.

The codec guarantees types, shapes and finite numbers; a message can still
say impossible things. Pure cores (time is an argument, no I/O): each check
returns None (believe it) or a stable reason key, used as a counter name.

`DetectionScreen` (central layer, every NodeDetections), with `s` the raw
capture stamp, `t` the receiver's clock, `o_max` the largest clock offset the
tracker corrects (`tracker.clock_max_offset_s`), `h` its history
(`min(tracker.history_s, tracker.max_latency_s)`):

- ``unknown_node``: the node is not in the site config;
- ``future_stamp``: `s > t + ahead` (`plausibility.stamp_ahead_s`, default
  `o_max + 0.2 s`): no clock offset the tracker accepts explains it;
- ``too_old``: `s < t - h - o_max` (epoch zero included): even the most
  favourable offset leaves it older than anything the tracker can re-filter;
- ``outside_map``: any position (person, valid joint or Gaussian mean, robot)
  farther than `map_reject_m` outside the hallway's rectangles: no camera of
  the site looks there (people at 1e9 m);
- ``bad_covariance``: a covariance (person or robot pose, valid Gaussians) that
  is not symmetric positive semi-definite, `C != C^T` or `lambda_min(C) < 0`
  (tolerance 1e-9 |C|): no sensor measures with negative variance, and such a
  matrix stamped ahead within the bound cost the tracker a real person.

Inside a believed message single persons are dropped (`Verdict.keep`), the
rest of the frame is used, and the drops are counted by reason:

- ``outside_map``: the person farther than `map_margin_m` outside the hallway
  (real nodes report such people: false detections behind a wall, reflections);
- ``too_fast``: a person whose nearest person of the same node's previous
  frame (dt = s - s_prev in (0, 2] s) lies within `same_person_m` but farther
  than `v_person_max dt + position_noise_m`: nobody walks that fast
  (a person farther than `same_person_m` from everyone is somebody new). The
  reference for the next frame holds every on-map person of this one, so a
  person who appears next to where somebody else stood costs one frame.

`RobotStateScreen` (central layer and world, every RobotState), with
`(p, s)` the last believed position and stamp, `a` its arrival:

- ``future_stamp``: `s' > t + ahead`;
- ``outside_map``: the bed's centre farther than `map_margin_m` outside;
- ``robot_jump``: `|p' - p| > 1.2 v_max dt + robot_jump_m` with
  `dt = min(|s' - s|, t - a + 0.1 s)`: the displacement the bed can make in
  the time that passed, where the time is bounded by the receiver's own clock
  so a forged stamp buys no distance (1.2: the centre speed may exceed the
  wheel speed slightly when both axles steer). Stamps need not increase: a
  reordered or replayed state within reach is harmless, and demanding
  increasing stamps would let one plausible state stamped ahead lock the real
  ones out;
- after `robot_resync_s` without a believed state the next plausible one is
  believed wherever it is (the bridge restarted, the bed was pushed by hand).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

UNKNOWN_NODE = "unknown_node"
FUTURE_STAMP = "future_stamp"
TOO_OLD = "too_old"
OUTSIDE_MAP = "outside_map"
TOO_FAST = "too_fast"
BAD_COVARIANCE = "bad_covariance"
ROBOT_JUMP = "robot_jump"
REASONS = (UNKNOWN_NODE, FUTURE_STAMP, TOO_OLD, OUTSIDE_MAP, BAD_COVARIANCE, TOO_FAST, ROBOT_JUMP)


def psd(cov: np.ndarray) -> bool:
    """Every matrix of `cov (..., n, n)` symmetric positive semi-definite (tolerance 1e-9 of its scale)."""
    c = np.asarray(cov, dtype=float)
    if c.size == 0:
        return True
    c = c.reshape(-1, c.shape[-2], c.shape[-1])
    scale = np.maximum(np.abs(c).max(axis=(1, 2)), 1e-300)
    if np.any(np.abs(c - np.swapaxes(c, 1, 2)).max(axis=(1, 2)) > 1e-9 * scale):
        return False
    return bool(np.all(np.linalg.eigvalsh(c)[:, 0] >= -1e-9 * scale))

_AHEAD_JITTER_S = 0.2
_SPEED_CHECK_MAX_DT_S = 2.0
_CENTRE_SPEED_FACTOR = 1.2
_ARRIVAL_SLACK_S = 0.1


class Verdict(NamedTuple):
    """`reason`: None if the message is believed, else why not. `keep (P,)`: the persons to use;
    `dropped`: reason -> persons dropped."""

    reason: str | None
    keep: np.ndarray
    dropped: dict[str, int]


def stamp_ahead_s(plausibility, tracker) -> float:
    """The configured bound on how far ahead a capture stamp may be (s)."""
    if plausibility.stamp_ahead_s is not None:
        return float(plausibility.stamp_ahead_s)
    return float(tracker.clock_max_offset_s) + _AHEAD_JITTER_S


class DetectionScreen:
    """Checks NodeDetections content (module docstring); keeps each node's last believed frame."""

    def __init__(self, node_ids, hallway, plausibility, tracker) -> None:
        """`hallway` a `HallwayGeometry`; `plausibility` a `PlausibilityConfig`; `tracker` a `TrackerConfig`."""
        self.node_ids = frozenset(str(n) for n in node_ids)
        self.hallway = hallway
        self.cfg = plausibility
        self.ahead_s = stamp_ahead_s(plausibility, tracker)
        self.oldest_s = min(tracker.history_s, tracker.max_latency_s) + tracker.clock_max_offset_s
        self._last: dict[str, tuple[float, np.ndarray]] = {}  # node -> (stamp s, person xy (P, 2))
        self.detail = ""  # what the last rejection was about (for the log)

    def _outside(self, xy: np.ndarray, what: str) -> bool:
        """Any point of `xy (N, 2)` farther than map_reject_m outside the hallway."""
        if not xy.size:
            return False
        ok = self.hallway.inside(xy, -self.cfg.map_reject_m)
        if bool(np.all(ok)):
            return False
        self.detail = f"{what} at {np.round(xy[~ok][0], 2).tolist()}"
        return True

    def check(self, node_id: str, stamp_s: float, now_s: float, *, pose: np.ndarray, robot_pose: np.ndarray,
              points: tuple[np.ndarray, ...] = (), covariances: tuple[np.ndarray, ...] = ()) -> Verdict:
        """`pose (P, 3)` people [x, y, yaw], `robot_pose (R, 3)`, `points` further `(N, 3)` positions
        (valid joints, Gaussian means) that must lie near the map. A believed frame is remembered."""
        people = np.asarray(pose, dtype=float).reshape(-1, 3)[:, :2]
        none = np.zeros(len(people), bool)

        def reject(reason: str) -> Verdict:
            return Verdict(reason, none, {})

        self.detail = ""
        if node_id not in self.node_ids:
            return reject(UNKNOWN_NODE)
        if stamp_s > now_s + self.ahead_s:
            return reject(FUTURE_STAMP)
        if stamp_s < now_s - self.oldest_s:
            return reject(TOO_OLD)
        robots = np.asarray(robot_pose, dtype=float).reshape(-1, 3)[:, :2]
        # one test over every position (the cost is per call, not per point)
        xy = np.concatenate([people, robots, *(np.asarray(p, dtype=float).reshape(-1, 3)[:, :2] for p in points)])
        if self._outside(xy, "position"):
            return reject(OUTSIDE_MAP)
        for k, c in enumerate(covariances):
            if not psd(c):
                self.detail = f"covariances[{k}]"
                return reject(BAD_COVARIANCE)
        on_map = self.hallway.inside(people, -self.cfg.map_margin_m) if len(people) else none
        keep = on_map.copy()
        last = self._last.get(node_id)
        if last is not None and keep.any() and len(last[1]):
            dt = stamp_s - last[0]
            if 0.0 < dt <= _SPEED_CHECK_MAX_DT_S:
                # d_i = min_j |p_i - q_j| over the node's previous frame
                d = np.min(np.linalg.norm(people[:, None, :] - last[1][None, :, :], axis=-1), axis=1)
                limit = self.cfg.person_speed_max_mps * dt + self.cfg.position_noise_m
                keep &= ~((d > limit) & (d < self.cfg.same_person_m))
        dropped = {}
        if not on_map.all():
            dropped[OUTSIDE_MAP] = int((~on_map).sum())
        if (on_map & ~keep).any():
            dropped[TOO_FAST] = int((on_map & ~keep).sum())
        if last is None or stamp_s > last[0]:
            self._last[node_id] = (float(stamp_s), people[on_map].copy())
        return Verdict(None, keep, dropped)


class RobotStateScreen:
    """Checks RobotState content (module docstring); remembers the last believed state."""

    def __init__(self, hallway, plausibility, tracker, v_max: float) -> None:
        self.hallway = hallway
        self.cfg = plausibility
        self.ahead_s = stamp_ahead_s(plausibility, tracker)
        self.v_max = float(v_max)
        self._last: tuple[np.ndarray, float, float] | None = None  # (xy (2,), stamp s, arrival s)

    def anchor(self, pose: np.ndarray, now_s: float) -> None:
        """Start from a known pose (the world knows where the bed starts): the first state must be near it."""
        self._last = (np.asarray(pose, dtype=float)[:2].copy(), float(now_s), float(now_s))

    def check(self, pose: np.ndarray, stamp_s: float, now_s: float) -> str | None:
        """`pose (3,)` [x, y, psi] stamped `stamp_s` (sender's clock), received at `now_s`. None if believed."""
        xy = np.asarray(pose, dtype=float)[:2]
        if stamp_s > now_s + self.ahead_s:
            return FUTURE_STAMP
        if not bool(self.hallway.inside(xy[None, :], -self.cfg.map_margin_m)[0]):
            return OUTSIDE_MAP
        last = self._last
        if last is not None and now_s - last[2] <= self.cfg.robot_resync_s:
            dt = min(abs(stamp_s - last[1]), max(now_s - last[2], 0.0) + _ARRIVAL_SLACK_S)
            if float(np.hypot(*(xy - last[0]))) > _CENTRE_SPEED_FACTOR * self.v_max * dt + self.cfg.robot_jump_m:
                return ROBOT_JUMP
        self._last = (xy.copy(), float(stamp_s), float(now_s))
        return None
