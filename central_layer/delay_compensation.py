"""Delay compensation: the central layer sees the world as it is now, from data that is late.

Every node frame arrives some tens of milliseconds after it was captured, by a
different delay per node and frame, in any order, stamped by a clock that may
be off. The robot's own state arrives late too. The method, in five steps:

1. **Capture-stamp application.** A frame is applied at the time it was
   *captured*, never at its arrival: every track is predicted to the frame's
   corrected capture stamp `t` (step 3), updated there, and the filter's
   time becomes `t` (`tracker.Tracker._process`). Frames of different nodes
   within `fusion_window_s` of each other form one group, one instant of
   data, fused across nodes first (`fusion.fuse_frames`). A frame whose
   stamp is older than `min(history_s, max_latency_s)` before the present,
   or older than data already pruned, is too late and counted, not applied
   (`CaptureHistory.late`).

2. **Out-of-order re-filtering.** The frames are kept in capture order with
   a snapshot of the track set before each processed group, for `history_s`
   (`CaptureHistory`). A frame older than data already used rolls the track
   set back to the snapshot before the first group it can change (it joins
   that group, or comes before it) and every later group is re-filtered in
   capture order, so the result equals that of in-order arrival. A group's
   fused detections are computed once and kept with it (`CaptureHistory.fused`);
   its clock evidence (step 3) is taken only the first time it is processed.

3. **Clock offsets.** A node stamps `s = t + o` (`o` its clock's offset from
   the CL clock); the tracker uses `t = s - o_hat` (`clock.ClockOffsets.correct`,
   `corrected_stamp`). `o_hat` is configured (`[tracker] clock_offsets_s`)
   and, with `estimate_clock_offsets`, estimated online: relative offsets
   from motion consistency (one node's detection against another's two
   detections of the same track that bracket it, interpolated), the common
   shift from causality (no latency is negative), see `clock.py`.

4. **Extrapolation to publish time.** Published tracks and the planner's
   people are the filter's state predicted, without changing the filter, to
   the publish (or plan) time `t_now` by `dt = t_now - t`: the IMM prediction
   (models mixed by the switching rates over dt, each model's CVTR or
   stopping prediction `x_m(t_now) = f_m(x_m0, dt)`, combined by the predicted
   model probabilities c_m: `x = sum_m c_m x_m`; `tracker.Tracker.tracks_at`,
   `imm.predict_combined`), so a person the data show stopping is not carried
   on at walking speed through the delay.

5. **The robot's own state rolled forward.** The bed's reported pose, stamped
   `t_s` by its bridge, is rolled forward to the plan time `t_now` with the
   input `u` it was commanded, through the kinematic model
   (`schemas.kinematics.step`, paper eqs. 8-11) in `n = ceil(a / ROLL_STEP_S)`
   equal steps of `a / n`, `a = clip(t_now - t_s, 0, ROBOT_ROLL_MAX_S)`
   (`robot_pose_at`): the planner starts from where the bed is, not where it was.

Steps 1, 2 and 5 live here; the clock estimator (3) is `clock.py`, the filter
and its extrapolation (1, 4) `tracker.py`. Pure: time is an argument (float s
on the CL clock, int ns for the robot's stamps), nothing reads a clock.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable
from operator import attrgetter
from typing import Any

import numpy as np

from schemas import kinematics

NS = 1_000_000_000
# Longest age of a robot state that is rolled forward (s): an older one is
# rolled forward this far only (the bridge reports at >= 10 Hz; a state this
# old is stale and the planner's state timeout is what acts on it).
ROBOT_ROLL_MAX_S = 0.5
# Longest step of the kinematic model in the roll-forward (s): the planner's
# own discretisation scale, so a 0.5 s roll-forward is 25 mid-heading steps.
ROLL_STEP_S = 0.02
# Slack of the time comparisons on corrected stamps (s): far below any
# sensor period, it only absorbs float rounding of `s - o_hat`.
_STAMP_EPS_S = 1e-9
_JOIN_EPS_S = 1e-12


# ------------------------------------------------------------------ step 5
def roll_forward(pose: np.ndarray, u: np.ndarray, age_s: float, l_f: float, l_r: float) -> np.ndarray:
    """Pose [X, Y, psi] (3,) moved on by `age_s` (s, >= 0) under the constant input u (4,)
    [v_f, v_r, d_f, d_r]: n = ceil(age_s / ROLL_STEP_S) steps of age_s / n of
    `kinematics.step`. A new array (3,)."""
    pose = np.array(pose, dtype=float)  # a writable copy: message arrays are read-only (numba kernels)
    u = np.asarray(u, float)
    steps = int(np.ceil(age_s / ROLL_STEP_S))
    for _ in range(steps):
        pose = kinematics.step(pose, u, l_f, l_r, age_s / steps)
    return pose


def robot_pose_at(state, now_ns: int, robot) -> np.ndarray:
    """The bed's pose at `now_ns` (CL clock, ns): its reported `state.pose`
    (a `schemas.messages.RobotState`, stamped `state.stamp_ns`) rolled forward
    over the report's age, clipped to [0, ROBOT_ROLL_MAX_S], with the input
    `state.commanded` (`roll_forward`; `robot`: l_f, l_r of `RobotConfig`). (3,)"""
    age_s = min(max((now_ns - state.stamp_ns) / NS, 0.0), ROBOT_ROLL_MAX_S)
    return roll_forward(state.pose, state.commanded, age_s, robot.l_f, robot.l_r)


# ------------------------------------------------------------------ step 3
def corrected_stamp(clock, node: str, stamp: float) -> float:
    """Capture time on the CL clock (s) of `node`'s stamp: t = s - o_hat with the
    `clock.ClockOffsets` `clock`, or the stamp itself when there is none (the
    baseline mode ignores clock offsets)."""
    return clock.correct(node, stamp) if clock is not None else stamp


# --------------------------------------------------------------- steps 1-2
class Entry:
    """A frame kept in the history at corrected stamp t, keyed by (corrected stamp, node, raw stamp).

    The key is built once here: bisection, re-filtering and pruning compare it many times per step.
    """

    __slots__ = ("t", "frame", "key")

    def __init__(self, t: float, frame) -> None:
        self.t = t
        self.frame = frame
        self.key: tuple[float, str, float] = (t, frame.node_id, frame.stamp)


_entry_key = attrgetter("key")
_entry_t = attrgetter("t")


class CaptureHistory:
    """The frames in capture order, the groups processed from them and the filter state before each.

    entries: `Entry`s sorted by key; groups: processed (t_first, t_last, keys) in time order;
    snapshots: the filter state (any object with `.copy()`) before each group; fused: the fused
    detections of a group, by its keys. Frames older than `pruned_until` can no longer be re-filtered.
    """

    def __init__(self, fusion_window_s: float, history_s: float, max_latency_s: float) -> None:
        self.window_s = float(fusion_window_s)
        self.history_s = float(history_s)
        self.max_latency_s = float(max_latency_s)
        self.entries: list[Entry] = []
        self.groups: list[tuple[float, float, tuple]] = []
        self.snapshots: list[Any] = []
        self.fused: dict[tuple, Any] = {}
        self.pruned_until = -np.inf
        self._observed: set[tuple] = set()  # groups whose clock evidence was taken

    def horizon(self, t_now: float) -> float:
        """Oldest corrected stamp still applied at `t_now`: t_now - min(history_s, max_latency_s)."""
        return t_now - min(self.history_s, self.max_latency_s)

    def late(self, t: float, t_now: float) -> bool:
        """True if a frame at corrected stamp `t` is too late at `t_now` (module docstring, step 1)."""
        return t < self.horizon(t_now) or t < self.pruned_until - _STAMP_EPS_S or (t_now - t) > self.max_latency_s

    def insert(self, t: float, frame) -> Entry | None:
        """Keep `frame` at corrected stamp `t`; None if that very frame is already kept."""
        e = Entry(t, frame)
        key = e.key
        i = bisect.bisect_left(self.entries, key, key=_entry_key)
        if i < len(self.entries) and self.entries[i].key == key:
            return None  # duplicate
        self.entries.insert(i, e)
        return e

    def rewind(self, t_new: float) -> tuple[Any | None, list[list[Entry]]]:
        """For new data from corrected stamp `t_new` on: the snapshot to restore (None: nothing is
        rolled back) and the groups to process from there, in capture order (step 2)."""
        g = len(self.groups)  # first processed group the new data could change (join it, or come before it)
        t_join = t_new - self.window_s - _JOIN_EPS_S
        for i, (t0, t1, _) in enumerate(self.groups):
            if t1 >= t_join:
                g = i
                break
        restored = None
        if g < len(self.groups):
            restored = self.snapshots[g]
            t_start = min(self.groups[g][0], t_new)
            del self.groups[g:]
            del self.snapshots[g:]
        else:
            t_start = t_new
        t_min = t_start - _JOIN_EPS_S
        todo = [e for e in self.entries if e.t >= t_min]
        if g == len(self.groups) and self.groups:
            # only frames after the last processed group are new (of the processed groups,
            # only those reaching t_min can hold a frame of todo)
            last_keys = {k for grp in self.groups if grp[1] >= t_min for k in grp[2]}
            todo = [e for e in todo if e.key not in last_keys]
        return restored, self._form_groups(todo)

    def begin(self, group: list[Entry], state) -> tuple[tuple, bool]:
        """Record that `group` is processed next, from `state` (snapshotted). Returns the group's
        keys and whether it is fresh (never processed before: its clock evidence counts)."""
        self.snapshots.append(state.copy())
        keys = tuple(e.key for e in group)
        self.groups.append((group[0].t, group[-1].t, keys))
        fresh = keys not in self._observed
        self._observed.add(keys)
        return keys, fresh

    def fused_detections(self, group: list[Entry], keys: tuple, fuse: Callable):
        """The fused detections of `group` (keys `keys`): `fuse(frames, stamps)` once, then kept."""
        d = self.fused.get(keys)
        if d is None:
            d = fuse([e.frame for e in group], [e.t for e in group])
            self.fused[keys] = d
        return d

    def _form_groups(self, entries: list[Entry]) -> list[list[Entry]]:
        """Greedy grouping in time order: one frame per node, all within fusion_window_s of the first."""
        groups: list[list[Entry]] = []
        cur: list[Entry] = []
        nodes: set[str] = set()  # the nodes of cur
        for e in entries:
            node = e.frame.node_id
            if cur and (e.t - cur[0].t > self.window_s or node in nodes):
                groups.append(cur)
                cur, nodes = [], set()
            cur.append(e)
            nodes.add(node)
        if cur:
            groups.append(cur)
        return groups

    def prune(self, horizon: float) -> None:
        """Forget the groups that ended before `horizon`, their frames, snapshots and fused detections."""
        n = 0
        while n < len(self.groups) and self.groups[n][1] < horizon:
            n += 1
        if not n:
            return
        self.pruned_until = max(self.pruned_until, self.groups[n - 1][1] + self.window_s)
        dropped = set(k for grp in self.groups[:n] for k in grp[2])
        # entries, and the entry keys of every group key, are in key order (by time): only
        # those up to the newest dropped time t_drop can be dropped ones
        t_drop = max(grp[1] for grp in self.groups[:n])
        del self.groups[:n]
        del self.snapshots[:n]
        i = bisect.bisect_right(self.entries, t_drop, key=_entry_t)
        self.entries = [e for e in self.entries[:i] if e.key not in dropped] + self.entries[i:]
        for k in [k for k in self.fused if k[0][0] <= t_drop and not dropped.isdisjoint(k)]:
            del self.fused[k]
        self._observed -= {k for k in self._observed if k[0][0] <= t_drop and not dropped.isdisjoint(k)}


__all__ = ["CaptureHistory", "Entry", "ROBOT_ROLL_MAX_S", "ROLL_STEP_S", "corrected_stamp", "robot_pose_at",
           "roll_forward"]
