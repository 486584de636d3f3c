"""The reference route: straight segments between waypoints, corners rounded by
circular arcs, sampled by arc length, with a speed profile.

Speed profile: v(s) = min(v_ref, yaw_rate_cap / |kappa(s)|), then limited by
|dv/dt| <= a (forward pass from v_start, backward pass to v_end): v_i^2 <= v_{i-1}^2 + 2 a ds.
The MPC reference over the horizon starts at the robot's projection s_0 on the
route and advances s_{k+1} = s_k + T_s v(s_k).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.geometry import wrap_angle

# Consecutive waypoints closer than this [m] make a zero-length segment (no heading).
_MIN_SEGMENT_M = 1e-6
# A corner turning by less than this [rad] is straight: no fillet arc.
_STRAIGHT_TURN_RAD = 1e-9
# Curvature floor [1/m] of the yaw-rate speed cap yaw_rate_cap / |kappa| on straight pieces (kappa = 0).
_MIN_CURVATURE = 1e-9
# Lower bound [m/s] of the speed when integrating t(s) = int ds / v (the profile may start at ~0).
_MIN_SPEED_MS = 1e-3
# The keep-right ramp takes at most this fraction of the first and of the last segment.
_RAMP_MAX_FRACTION = 0.4
# Consecutive segment directions whose cross product is below this are parallel (no intersection).
_PARALLEL_CROSS = 1e-9


class RouteError(ValueError):
    """The waypoints do not define a usable route."""


@dataclass
class Route:
    """Sampled route: arc length ``s (S,)``, points ``xy (S, 2)``, tangent heading ``psi (S,)``
    (unwrapped), curvature ``kappa (S,)``, reference speed ``v (S,)``, and the waypoints ``(W, 2)``."""

    s: np.ndarray
    xy: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray
    v: np.ndarray
    waypoints: np.ndarray
    steer: np.ndarray | None = None  # (S, 2) feed-forward [d_f, d_r]

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def end(self) -> np.ndarray:
        return self.xy[-1]

    @staticmethod
    def from_waypoints(waypoints, *, turn_radius: float, v_ref: float, accel: float, yaw_rate_cap: float,
                       v_start: float, v_end: float = 0.05, ds: float = 0.02,
                       axles: tuple[float, float] | None = None, steer_rate: float | None = None,
                       lane_offset: float = 0.0, lane_ramp: float = 3.0) -> "Route":
        """Build the route; with ``axles`` (l_f, l_r) and ``steer_rate`` [rad/s] also the feed-forward
        steering of the curvature (see ``steering_feedforward``); ``lane_offset`` [m] keeps the route
        that far to the right of the waypoint polyline, reached ``lane_ramp`` metres after the start
        and left as far before the end (see ``keep_right``)."""
        wp = np.asarray(waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) < 2 or not np.isfinite(wp).all():
            raise RouteError(f"route waypoints must be a finite (W>=2, 2) array, got shape {wp.shape}")
        original = wp
        if lane_offset != 0.0:
            wp = keep_right(wp, lane_offset, lane_ramp)
        xy, psi, kappa = _filleted_polyline(wp, turn_radius, ds)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        v = speed_profile(s, kappa, v_ref=v_ref, accel=accel, yaw_rate_cap=yaw_rate_cap, v_start=v_start, v_end=v_end)
        steer = None
        if axles is not None and steer_rate is not None:
            steer = steering_feedforward(s, kappa, v, axles[0], axles[1], steer_rate)
        return Route(s, xy, psi, kappa, v, original, steer)

    def project(self, p: np.ndarray, s_hint: float = 0.0, back: float = 1.0, ahead: float = 3.0) -> float:
        """Arc length of the closest route point to ``p (2,)`` within [s_hint - back, s_hint + ahead]."""
        i0, i1 = np.searchsorted(self.s, [s_hint - back, s_hint + ahead])
        i1 = max(i1, i0 + 1)
        d = np.sum((self.xy[i0:i1] - np.asarray(p)[:2]) ** 2, axis=1)
        return float(self.s[i0 + int(np.argmin(d))])

    def at(self, s: np.ndarray):
        """Interpolated (xy ``(..., 2)``, psi ``(...)``, v ``(...)``) at arc lengths ``s``."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        return np.stack([x, y], -1), np.interp(s, self.s, self.psi), np.interp(s, self.s, self.v)

    def horizon(self, s0: float, n: int, t_s: float, v_cap: float | None = None):
        """Reference states ``(n, 3)``, speeds ``(n,)`` and feed-forward steering ``(n, 2)``
        (zeros without ``steer``) at horizon steps 1..n from arc length s0 (inputs j use step j+1);
        ``v_cap`` [m/s] caps the speed profile: s_{k+1} = s_k + T_s min(v(s_k), v_cap)."""
        cap = np.inf if v_cap is None else v_cap
        ss = np.empty(n)
        s = s0
        for k in range(n):
            s = min(s + t_s * min(float(np.interp(s, self.s, self.v)), cap), self.length)
            ss[k] = s
        xy, psi, v = self.at(ss)
        v = np.minimum(v, cap)
        if self.steer is None:
            steer = np.zeros((n, 2))
        else:
            sc = np.clip(ss, 0.0, self.length)
            steer = np.stack([np.interp(sc, self.s, self.steer[:, 0]), np.interp(sc, self.s, self.steer[:, 1])], 1)
        return np.concatenate([xy, psi[:, None]], 1), v, steer


def _filleted_polyline(wp: np.ndarray, turn_radius: float, ds: float):
    """The polyline ``wp (W, 2)`` with its corners rounded by arcs of ``turn_radius`` (shrunk to fit the
    segments), sampled every <= ``ds`` [m]: (xy ``(S, 2)``, heading psi ``(S,)`` unwrapped, curvature
    kappa ``(S,)``). Fillet tangent length t = r tan(|alpha| / 2), alpha the corner's turn."""
    seg = np.diff(wp, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    if (seg_len < _MIN_SEGMENT_M).any():
        raise RouteError("route waypoints must be distinct (a segment has zero length)")
    heads = np.arctan2(seg[:, 1], seg[:, 0])
    # Tangent length of each corner's fillet: t = r tan(|alpha| / 2), shrunk to fit the segments.
    turn = wrap_angle(np.diff(heads))
    tl = np.zeros(len(wp))
    for i, a in enumerate(turn, start=1):
        tl[i] = turn_radius * np.tan(abs(a) / 2)
    for i in range(1, len(wp) - 1):
        lim = 0.5 * min(seg_len[i - 1], seg_len[i])
        tl[i] = min(tl[i], lim)
    pieces_xy, pieces_psi, pieces_k = [], [], []
    for i in range(len(seg)):
        d = seg[i] / seg_len[i]
        a = wp[i] + d * tl[i]
        b = wp[i + 1] - d * tl[i + 1]
        n = max(int(np.ceil(np.linalg.norm(b - a) / ds)), 1)
        t = np.linspace(0, 1, n, endpoint=False)
        pieces_xy.append(a + t[:, None] * (b - a))
        pieces_psi.append(np.full(n, heads[i]))
        pieces_k.append(np.zeros(n))
        if i + 1 < len(seg) and abs(turn[i]) > _STRAIGHT_TURN_RAD:
            # Arc from b (heading heads[i]) turning by turn[i] with radius r = tl / tan(|a|/2).
            r = tl[i + 1] / np.tan(abs(turn[i]) / 2)
            sgn = np.sign(turn[i])
            centre = b + sgn * r * np.array([-d[1], d[0]])
            n_arc = max(int(np.ceil(r * abs(turn[i]) / ds)), 2)
            ang = heads[i] + np.linspace(0, turn[i], n_arc, endpoint=False)
            pts = centre + sgn * r * np.stack([np.sin(ang), -np.cos(ang)], 1)
            pieces_xy.append(pts)
            pieces_psi.append(ang)
            pieces_k.append(np.full(n_arc, sgn / r))
    pieces_xy.append(wp[-1:])
    pieces_psi.append(heads[-1:])
    pieces_k.append(np.zeros(1))
    return np.concatenate(pieces_xy), np.unwrap(np.concatenate(pieces_psi)), np.concatenate(pieces_k)


def speed_profile(s: np.ndarray, kappa: np.ndarray, *, v_ref: float, accel: float, yaw_rate_cap: float,
                  v_start: float, v_end: float) -> np.ndarray:
    """Reference speed ``(S,)`` at arc lengths ``s (S,)`` with curvature ``kappa (S,)`` (module docstring):
    min(v_ref, yaw_rate_cap / |kappa|), then v_i^2 <= v_{i-1}^2 + 2 a ds forward from v_start and
    backward from v_end, and never below min(v_start, v_end)."""
    v = np.minimum(v_ref, yaw_rate_cap / np.maximum(np.abs(kappa), _MIN_CURVATURE))
    dss = np.diff(s)
    v[0] = min(v[0], v_start)
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * accel * dss[i - 1]))
    v[-1] = min(v[-1], v_end)
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * accel * dss[i]))
    return np.maximum(v, min(v_start, v_end))


def keep_right(wp: np.ndarray, offset: float, ramp: float) -> np.ndarray:
    """Waypoints of the polyline shifted ``offset`` to the right of travel (the social convention
    of keeping right so that oncoming people get the wide side), joined to the unshifted start
    and end over ``ramp`` metres. Interior corners are the intersections of the shifted lines."""
    seg = np.diff(wp, axis=0)
    ln = np.linalg.norm(seg, axis=1)
    if (ln < _MIN_SEGMENT_M).any():
        raise RouteError("route waypoints must be distinct (a segment has zero length)")
    d = seg / ln[:, None]
    n = np.stack([d[:, 1], -d[:, 0]], 1)                    # right-hand normals
    pts = [wp[0], wp[0] + min(ramp, _RAMP_MAX_FRACTION * ln[0]) * d[0] + offset * n[0]]
    for i in range(1, len(wp) - 1):
        a, b = wp[i] + offset * n[i - 1], wp[i] + offset * n[i]
        cross = d[i - 1, 0] * d[i, 1] - d[i - 1, 1] * d[i, 0]
        if abs(cross) < _PARALLEL_CROSS:
            pts.append(a)
            continue
        tpar = ((b - a)[0] * d[i, 1] - (b - a)[1] * d[i, 0]) / cross
        pts.append(a + tpar * d[i - 1])
    pts += [wp[-1] - min(ramp, _RAMP_MAX_FRACTION * ln[-1]) * d[-1] + offset * n[-1], wp[-1]]
    return np.array(pts)


def steering_feedforward(s, kappa, v, l_f: float, l_r: float, steer_rate: float) -> np.ndarray:
    """Steering ``(S, 2)`` that follows curvature kappa with no lateral CG velocity:
    d_f = atan(l_f kappa), d_r = -atan(l_r kappa), then the largest profile below it that never
    changes faster than ``steer_rate``: d(t_i) = sign * min_j (|d_j| + rate |t_i - t_j|)
    (ramps up inside a bend and back to zero by its end), t(s) = int ds / v."""
    t = np.concatenate([[0.0], np.cumsum(np.diff(s) / np.maximum(0.5 * (v[1:] + v[:-1]), _MIN_SPEED_MS))])
    out = np.zeros((len(s), 2))
    for col, lever, sgn in ((0, l_f, 1.0), (1, l_r, -1.0)):
        d = sgn * np.arctan(lever * kappa)
        for part in (np.maximum(d, 0.0), np.minimum(d, 0.0)):
            a = np.abs(part)
            if not a.any():
                continue
            env = np.min(a[None, :] + steer_rate * np.abs(t[:, None] - t[None, :]), axis=1)
            out[:, col] += np.sign(part.sum()) * env
    return out
