"""Per-node clock offsets: configured, and estimated online.

A node's capture stamp is `s = t + o` where `t` is the true capture time on
the central layer's clock and `o` the node's clock offset. The tracker uses
the corrected stamp `s - o_hat`. Two kinds of evidence estimate `o`:

1. Motion consistency (relative offsets). If node i's residual offset is
   `d_i = o_i - o_hat_i`, its detection at corrected stamp `t` shows where
   the object was at `t - d_i`. Node j's two detections of the same track
   that bracket `t` (at t1 < t < t2, linearly interpolated to `t`) show where
   it was at `t - d_j`; for an object moving with velocity `u`
                 r = z_i(t) - z_j(t) ~= -u (d_i - d_j) + e,   e ~ N(0, S),
   S = C_i + (1-w)^2 C_j1 + w^2 C_j2 (w the interpolation weight). This is a
   direct measurement of the *relative* offset: no filter in between absorbs
   it, and an interpolation has no term from an error of the track's
   velocity, which only sets the direction `u` (taken from the track before
   the earliest of the three detections, so it is independent of their
   noise). Outliers across the motion are gated. Weighted least squares per
   node pair,

       d_ij = - sum(u^T S^-1 r) / sum(u^T S^-1 u),

   and over all pairs `min sum_ij I_ij (rho_i - rho_j - k_ij d_ij)^2` gives the
   corrections rho (up to a common constant); `o_hat_i += gain * rho_i`. Each
   batch of evidence (information >= _MIN_INFO) is weighed recursively against
   what is already known, k_ij = I_new / (I_acc + I_new) (a scalar Kalman
   gain for a constant offset; I_acc fades slowly so drift is followed).

2. Causality (absolute gauge). Motion consistency cannot see a shift common
   to all nodes. Arrival stamps on the central layer's clock bound it: the
   latency `L_i = a - t = m_i + o_i` can never be negative, with
   `m_i` = low quantile of (arrival - raw stamp). With relative offsets
   `o_i = r_i + c`, the common shift must satisfy `c >= max_i(-(m_i + r_i))`.
   Among the hypotheses "node j's clock is as configured"
   (`c_j = cfg_j - r_j`), the one with the smallest total deviation from the
   configuration (L1: the weighted median; with one faulty node out of any
   number, that node is blamed) that is causal is taken; ties go to the
   smaller latencies. Example, two nodes, node 1 stamps 80 ms late, 40 ms true
   latency: `r = (80, 0) ms`, `m = (-40, 40) ms`; hypothesis "node 2 right"
   (`c = 0`) is causal, "node 1 right" (`c = -80`: node 2 latency -40 ms)
   is not, so node 1 gets +80 ms. The mirror case (node 1 80 ms early) leaves
   both hypotheses causal and the smaller-latency one is the true one.

Pure: time is an argument, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

_CAUSAL_TOL_S = 0.005
_MIN_ARRIVALS = 10
_ARRIVAL_QUANTILE = 0.02
_FORGET = 0.8
_PAIR_GATE_CHI2 = 6.6  # 1 dof, 99 %
# Ridge on the relative corrections (s^-1 units of sqrt(information)): fixes the gauge the
# relative offsets leave free, far below any pair's weight sqrt(_MIN_INFO) ~ 77.
_GAUGE_RIDGE = 1e-3
# Gauge hypotheses whose L1 deviation from the configuration is within this (s) are ties.
_TIE_TOL_S = 1e-3
# Arrival latencies kept per node for the causality bound (at 10 Hz: 40 s).
_ARRIVALS_KEPT = 400
_MIN_INFO = 6.0e3  # s^-2: relative offset standard deviation <= ~13 ms before it is used
# Longest span of two detections of one node interpolated for clock offsets (s).
_PAIR_GAP_S = 0.25
# Detections per node kept in a track's history (`Track.recent`) for the interpolation.
_RECENT_PER_NODE = 3


@dataclass
class _NodeStats:
    arrivals: deque = field(default_factory=lambda: deque(maxlen=_ARRIVALS_KEPT))  # arrival - raw stamp (s)


@dataclass
class _PairStats:
    info: float = 0.0  # sum u^T S^-1 u
    score: float = 0.0  # sum u^T S^-1 r
    samples: int = 0


class ClockOffsets:
    """Configured + online-estimated clock offset of every node (seconds).

    `offset(node)` is the current estimate `o_hat` (node clock minus CL clock);
    `correct(node, stamp)` maps a node stamp to the CL time base.
    """

    def __init__(
        self,
        configured: dict[str, float] | None = None,
        *,
        estimate: bool = True,
        update_period_s: float = 1.0,
        min_speed: float = 0.3,
        gain: float = 0.8,
        max_offset_s: float = 0.5,
    ) -> None:
        self._cfg = dict(configured or {})
        self._est: dict[str, float] = dict(self._cfg)
        self._stats: dict[str, _NodeStats] = {}
        self._pairs: dict[tuple[str, str], _PairStats] = {}
        self._pair_info: dict[tuple[str, str], float] = {}
        self.estimate = bool(estimate)
        self.update_period_s = float(update_period_s)
        self.min_speed = float(min_speed)
        self.gain = float(gain)
        self.max_offset_s = float(max_offset_s)
        self._last_revision: float | None = None
        self.revisions = 0

    @classmethod
    def from_config(cls, cfg) -> "ClockOffsets":
        """The offsets of `[tracker]` (a `schemas.config.tracking.TrackerConfig`): configured
        `clock_offsets_s`, estimated online with `estimate_clock_offsets` and the `clock_*` settings."""
        return cls(
            cfg.clock_offsets_s,
            estimate=cfg.estimate_clock_offsets,
            update_period_s=cfg.clock_update_period_s,
            min_speed=cfg.clock_min_speed,
            gain=cfg.clock_gain,
            max_offset_s=cfg.clock_max_offset_s,
        )

    # -- queries -----------------------------------------------------------
    def configured(self, node: str) -> float:
        return float(self._cfg.get(node, 0.0))

    def offset(self, node: str) -> float:
        return float(self._est.get(node, self.configured(node)))

    def correct(self, node: str, stamp: float) -> float:
        """CL-clock time of a node stamp: t = s - o_hat."""
        return float(stamp) - self.offset(node)

    def offsets(self) -> dict[str, float]:
        return {n: self.offset(n) for n in sorted(set(self._est) | set(self._stats))}

    def _node(self, node: str) -> _NodeStats:
        st = self._stats.get(node)
        if st is None:
            st = self._stats[node] = _NodeStats()
            self._est.setdefault(node, self.configured(node))
        return st

    # -- evidence ----------------------------------------------------------
    def observe_arrival(self, node: str, raw_stamp: float, arrival: float) -> None:
        """A message of `node` stamped `raw_stamp` (node clock) arrived at `arrival` (CL clock)."""
        self._node(node).arrivals.append(float(arrival) - float(raw_stamp))

    def observe_pair(
        self, node_i: str, node_j: str, velocity: np.ndarray, residual: np.ndarray, S: np.ndarray
    ) -> None:
        """Residual `r (2,)` of node i's detection against node j's interpolated to the same time (module docstring).

        `velocity (2,)` of the object, `S (2, 2)` the residual's covariance. Slow objects carry no timing
        information and are skipped.
        """
        if not self.estimate or node_i == node_j:
            return
        u = np.asarray(velocity, dtype=float)
        if not np.all(np.isfinite(u)) or float(np.hypot(u[0], u[1])) < self.min_speed:
            return
        r = np.asarray(residual, dtype=float)
        S = np.asarray(S, dtype=float)
        try:
            Wu = np.linalg.solve(S, u)
        except np.linalg.LinAlgError:
            return
        # outliers (a wrong association, a false detection): the component of r across the
        # motion carries no timing, so gate on it alone (symmetric: no bias along the motion)
        n = np.array([-u[1], u[0]])
        if float((n @ r) ** 2 / (n @ S @ n)) > _PAIR_GATE_CHI2:
            return
        self._node(node_i)
        self._node(node_j)
        key, sign = ((node_i, node_j), 1.0) if node_i < node_j else ((node_j, node_i), -1.0)
        st = self._pairs.setdefault(key, _PairStats())
        st.info += float(u @ Wu)
        st.score += sign * float(r @ Wu)
        st.samples += 1

    def observe_tracks(self, pairs: list, members, fresh: bool) -> None:
        """Motion-consistency evidence (module docstring, 1.) from one group's matched pairs.

        pairs: (track, detection row) of the group, members: per detection row the node detections
        fused into it (`frames.Member`s). For each member of node i at stamp t2, the same track's
        previous detection of that node (t1, p1, C1) and every detection of another node j at
        t1 < t_j < t2 give, with w = (t_j - t1) / (t2 - t1),
            r = p_j - ((1 - w) p1 + w p2),   S = C_j + (1 - w)^2 C1 + w^2 C2     (`observe_pair`),
        with the track's velocity before t1 as the direction, when the track is confirmed and the
        group `fresh` (never processed before). Every member then joins the track's history
        `track.recent` (node -> the last _RECENT_PER_NODE (stamp, position, cov, velocity)).
        """
        n_members = len(members)
        for tr, j in pairs:
            if n_members <= j:
                continue
            yaw, v = tr.x.item(2), tr.x.item(3)
            u = (v * math.cos(yaw), v * math.sin(yaw))  # the track's velocity (vx, vy)
            recent = tr.recent
            take = tr.confirmed and fresh
            for m in members[j]:
                node, stamp = m.node_id, m.stamp
                hist = recent.get(node, ())  # a tuple of <= _RECENT_PER_NODE detections
                if take and hist:
                    self._observe_bracketed(recent, m, hist[-1])
                if not hist or hist[-1][0] <= stamp:
                    recent[node] = (hist + ((stamp, m.position, m.cov, u),))[-_RECENT_PER_NODE:]

    def _observe_bracketed(self, recent: dict, m, prev: tuple) -> None:
        """`observe_pair` for member m against the interpolation from its node's previous detection
        prev = (t1, p1, C1, u1) to it, at every other node's detection in between (`observe_tracks`)."""
        # the velocity the track had before the earliest of these detections:
        # independent of their noise (a velocity that already saw them is correlated with it)
        t1, p1, C1, u1 = prev
        span = m.stamp - t1
        if not 0.0 < span <= _PAIR_GAP_S:
            return
        for other, ohist in recent.items():
            if other == m.node_id:
                continue
            for ti, pi, Ci, _ in ohist:
                if t1 < ti < m.stamp:
                    w = (ti - t1) / span
                    pj = (1.0 - w) * p1 + w * m.position
                    Cj = (1.0 - w) ** 2 * C1 + w**2 * m.cov
                    self.observe_pair(other, m.node_id, u1, pi - pj, Ci + Cj)

    # -- revision ----------------------------------------------------------
    def maybe_update(self, t: float) -> bool:
        """Revise the estimates if `update_period_s` of data time has passed; True if revised."""
        if not self.estimate:
            return False
        if self._last_revision is None:
            self._last_revision = float(t)
            return False
        if float(t) - self._last_revision < self.update_period_s:
            return False
        self._last_revision = float(t)
        self._revise()
        return True

    def relative(self) -> dict[tuple[str, str], tuple[float, float]]:
        """Measured d_ij = residual(i) - residual(j) (s) and its information, per pair (i < j) with enough data."""
        return {k: (-st.score / st.info, st.info) for k, st in self._pairs.items() if st.info >= _MIN_INFO}

    def _revise(self) -> None:
        nodes = sorted(self._stats)
        if not nodes:
            return
        rel = self.relative()
        for k in rel:  # consumed; pairs short of information keep accumulating
            del self._pairs[k]
        # recursive weighting: a new measurement of information I against the
        # information I_acc already in the estimate moves it by I / (I_acc + I)
        # (first measurement: fully), I_acc fading by `_FORGET` per use (drift)
        gains = {}
        for k, (d, info) in rel.items():
            acc = self._pair_info.get(k, 0.0)
            gains[k] = info / (acc + info)
            self._pair_info[k] = _FORGET * (acc + info)
        # 1. relative corrections: min sum I_ij (rho_i - rho_j - d_ij)^2 (+ a tiny ridge for the gauge)
        idx = {n: k for k, n in enumerate(nodes)}
        rho = np.zeros(len(nodes))
        if rel:
            A = np.zeros((len(rel) + len(nodes), len(nodes)))
            y = np.zeros(len(rel) + len(nodes))
            for r, ((i, j), (d, info)) in enumerate(rel.items()):
                w = np.sqrt(info)
                A[r, idx[i]], A[r, idx[j]], y[r] = w, -w, w * d * gains[(i, j)]
            A[len(rel):] = _GAUGE_RIDGE * np.eye(len(nodes))
            rho = np.linalg.lstsq(A, y, rcond=None)[0]
        r = {n: self.offset(n) + self.gain * float(rho[idx[n]]) for n in nodes}
        # 2. absolute gauge: o_i = r_i + c, c from the causal L1 hypothesis
        c = self._gauge(nodes, r)
        for n in nodes:
            self._est[n] = float(np.clip(r[n] + c, -self.max_offset_s, self.max_offset_s))
        self.revisions += 1

    def _gauge(self, nodes: list[str], r: dict[str, float]) -> float:
        cfg = {n: self.configured(n) for n in nodes}
        # causality: latency_i = m_i + o_i >= 0  ->  c >= -(m_i + r_i)
        bounds = []
        for n in nodes:
            arr = self._stats[n].arrivals
            if len(arr) >= _MIN_ARRIVALS:
                m = float(np.quantile(np.fromiter(arr, float), _ARRIVAL_QUANTILE))
                bounds.append(-(m + r[n]))
        c_min = max(bounds) if bounds else -np.inf
        cands = sorted({cfg[n] - r[n] for n in nodes})

        def cost(c: float) -> float:
            return float(sum(abs(r[n] + c - cfg[n]) for n in nodes))

        feasible = [c for c in cands if c >= c_min - _CAUSAL_TOL_S]
        if not feasible:
            return float(c_min)
        best = min(cost(c) for c in feasible)
        ties = [c for c in feasible if cost(c) <= best + _TIE_TOL_S]
        if bounds:
            return float(min(ties))  # smaller common shift = smaller latencies
        return float(min(ties, key=abs))
