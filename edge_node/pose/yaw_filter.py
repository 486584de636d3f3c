"""Temporal yaw fusion of one node: torso yaw + walking direction over frames.

A single frame's torso yaw is noisy (keypoint noise ~2 % of the body height
across the ray, and the left-right depth difference of a person facing the
camera is barely observed). The node keeps short tracklets of its people
(Hungarian association on the cost |p - p_pred| + assoc_yaw_m (1 - cos(z - yaw)) / 2,
gated on the distance `gate_m`: two people passing within centimetres of each other in
opposite directions keep their own tracklets) and per tracklet two small Kalman filters:

- position / velocity, constant velocity:  x_k = F x_{k-1} + w,  z = position
- yaw / yaw rate, constant turn rate:      y_k = [[1, dt], [0, 1]] y_{k-1} + w,
  measured by the torso yaw (variance max(yaw_var, min_var)) and, when the
  person walks faster than `min_speed`, by the direction of the velocity
  (variance (sigma_v / speed)^2 + facing_var: people mostly face where they go)
  unless it is more than `facing_gate` off the current yaw (turning on the
  spot, stepping aside: the lagging velocity would drag the yaw)

Front and back. A torso seen with its left and right joints swapped (a detector's
left/right mix-up, 2 % of the views; or one whose nose is missed) gives a yaw about pi
off, and an innovation of ~pi with a Kalman gain of 0.5 would drag the yaw by 90 deg
(measured on the perception bench: one swapped frame turned the estimate of a person
standing still by 87 deg, and such frames made most of the yaw RMSE). So a torso yaw
whose innovation exceeds `flip_gate` (110 deg: a person turning at 2 rad/s changes
yaw by 11 deg per frame) is taken as front/back flipped and applied as z + pi; if
`flip_confirm` (3; 2 while the tracklet has at most flip_confirm + 1 measurements) such
measurements come in a row, the tracklet is the one that is flipped (it started on a
swapped view) and its yaw is turned by pi instead.

Innovations are wrapped to (-pi, pi]. The defaults (variance floor 20 deg,
facing 5 deg, gate 60 deg, yaw acceleration 6 rad/s^2) were chosen on the
perception bench's walkers (seed 0). Tracklets not seen for `max_age_s` are
dropped (they coast through missed frames; before, a single missed frame restarted the
tracklet from its next torso yaw, flipped or not). Pure numpy; time is the argument.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from schemas.geometry import wrap_angle


# a new tracklet's velocity variance (m^2/s^2) and yaw-rate variance (rad^2/s^2): about 1 m/s and
# 1 rad/s, a walking person's scale, until measurements say more
_NEW_VELOCITY_VAR = 1.0
_NEW_YAW_RATE_VAR = 1.0
# the velocity's direction is used as a yaw measurement only from this many measurements on
# (the first two give no velocity of their own)
_MIN_HITS_HEADING = 3
# assignment cost of a (person, tracklet) pair outside the gate: above any gated cost
_FORBIDDEN_COST = 1e6


@dataclass
class _Track:
    t: float
    x: np.ndarray  # [x, y, vx, vy]
    P: np.ndarray  # (4, 4)
    y: np.ndarray  # [yaw, yaw_rate]
    Py: np.ndarray  # (2, 2)
    seen: float = 0.0  # time of the last measurement
    hits: int = 1
    flips: int = 0  # torso yaws in a row that looked front/back flipped


@dataclass
class YawFilter:
    """Stateful per-node yaw smoother (see module docstring)."""

    gate_m: float = 0.7
    max_age_s: float = 0.6
    pos_sigma_m: float = 0.08
    accel_sigma: float = 2.0  # m/s^2
    yaw_accel_sigma: float = 6.0  # rad/s^2
    min_yaw_var: float = np.radians(20.0) ** 2  # floor: the Laplace variance of one frame is optimistic
    min_speed: float = 0.6
    facing_var: float = np.radians(5.0) ** 2
    facing_gate: float = np.radians(60.0)  # velocity direction this far from the yaw: turning or side-stepping
    flip_gate: float = np.radians(110.0)  # a torso yaw this far from the prediction is front/back flipped
    flip_confirm: int = 3  # so many flipped-looking torso yaws in a row: the tracklet is the flipped one
    assoc_yaw_m: float = 0.3  # association cost of opposite yaws (m), see update()
    tracks: list[_Track] = field(default_factory=list)

    def _predict(self, tr: _Track, t: float) -> None:
        dt = max(t - tr.t, 0.0)
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        q = self.accel_sigma**2
        G = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
        tr.x = F @ tr.x
        tr.P = F @ tr.P @ F.T + q * G @ G.T
        Fy = np.array([[1.0, dt], [0.0, 1.0]])
        gy = np.array([dt**2 / 2, dt])
        tr.y = Fy @ tr.y
        tr.y[0] = wrap_angle(tr.y[0])
        tr.Py = Fy @ tr.Py @ Fy.T + self.yaw_accel_sigma**2 * np.outer(gy, gy)
        tr.t = t

    def _yaw_update(self, tr: _Track, z: float, r: float) -> None:
        S = tr.Py[0, 0] + r
        K = tr.Py[:, 0] / S
        tr.y = tr.y + K * wrap_angle(z - tr.y[0])
        tr.y[0] = wrap_angle(tr.y[0])
        tr.Py = tr.Py - np.outer(K, tr.Py[0, :])

    def update(self, t: float, position: np.ndarray, yaw: np.ndarray, yaw_var: np.ndarray):
        """Frame at time t: position (P, 2), torso yaw (P,), yaw_var (P,) -> fused (yaw (P,), yaw_var (P,))."""
        position = np.asarray(position, dtype=float).reshape(-1, 2)
        p = position.shape[0]
        self.tracks = [tr for tr in self.tracks if t - tr.seen <= self.max_age_s]
        for tr in self.tracks:
            self._predict(tr, t)
        assign = self._associate(position, yaw)
        out_yaw = np.array(yaw, dtype=float)
        out_var = np.array(yaw_var, dtype=float)
        new_tracks = []
        for i in range(p):
            rz = max(float(yaw_var[i]), self.min_yaw_var)
            if assign[i] < 0:
                new_tracks.append(self._new_track(t, position[i], float(yaw[i]), rz))
                continue
            tr = self.tracks[assign[i]]
            self._measure(tr, t, position[i], float(yaw[i]), rz)
            out_yaw[i] = tr.y[0]
            out_var[i] = tr.Py[0, 0]
            new_tracks.append(tr)
        # tracklets not seen in this frame coast until max_age_s (a missed detection or an
        # occluded frame must not restart a person's yaw from one torso measurement)
        kept = set(assign[assign >= 0].tolist())
        new_tracks += [tr for k, tr in enumerate(self.tracks) if k not in kept]
        self.tracks = new_tracks
        return out_yaw, out_var

    def _associate(self, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """position (P, 2), yaw (P,) -> the predicted tracklet of each (P,), -1 for none within `gate_m`.

        cost = distance + assoc_yaw_m (1 - cos(yaw - track yaw)) / 2: two people passing
        within a few cm of each other keep their tracklets (their yaws differ)."""
        p = position.shape[0]
        assign = np.full(p, -1)
        if self.tracks and p:
            pred = np.array([tr.x[:2] for tr in self.tracks])
            D = np.linalg.norm(position[:, None] - pred[None], axis=-1)
            ty = np.array([tr.y[0] for tr in self.tracks])
            C = D + self.assoc_yaw_m * 0.5 * (1.0 - np.cos(np.asarray(yaw, float)[:, None] - ty[None]))
            r, c = linear_sum_assignment(np.where(D <= self.gate_m, C, _FORBIDDEN_COST))
            ok = D[r, c] <= self.gate_m
            assign[r[ok]] = c[ok]
        return assign

    def _new_track(self, t: float, position: np.ndarray, yaw: float, rz: float) -> _Track:
        """A tracklet born at time t on one measurement: at rest, its yaw the torso yaw (variance rz)."""
        r = self.pos_sigma_m**2
        return _Track(t, np.r_[position, 0.0, 0.0], np.diag([r, r, _NEW_VELOCITY_VAR, _NEW_VELOCITY_VAR]),
                      np.array([yaw, 0.0]), np.diag([rz, _NEW_YAW_RATE_VAR]), seen=t)

    def _measure(self, tr: _Track, t: float, position: np.ndarray, z: float, rz: float) -> None:
        """Update tracklet tr (predicted to t) with one person's position (2,) and torso yaw z (variance rz),
        then with its walking direction (module docstring)."""
        R = np.eye(2) * self.pos_sigma_m**2
        Hm = np.zeros((2, 4))
        Hm[0, 0] = Hm[1, 1] = 1.0
        S = Hm @ tr.P @ Hm.T + R
        K = tr.P @ Hm.T @ np.linalg.inv(S)
        tr.x = tr.x + K @ (position - tr.x[:2])
        tr.P = (np.eye(4) - K @ Hm) @ tr.P
        tr.hits += 1
        tr.seen = t
        self._yaw_update(tr, self._unflip(tr, z), rz)
        v = tr.x[2:]
        speed = float(np.hypot(*v))
        heading = float(np.arctan2(v[1], v[0]))
        if tr.hits >= _MIN_HITS_HEADING and speed >= self.min_speed and abs(wrap_angle(heading - tr.y[0])) <= self.facing_gate:
            sv2 = float(np.trace(tr.P[2:, 2:])) / 2
            self._yaw_update(tr, heading, sv2 / speed**2 + self.facing_var)

    def _unflip(self, tr: _Track, z: float) -> float:
        """The torso yaw z to apply to tr: z + pi for a view that looks front/back flipped, or z
        after turning the tracklet by pi when `flip_confirm` such views came in a row."""
        if abs(wrap_angle(z - tr.y[0])) <= self.flip_gate:
            tr.flips = 0
            return z
        tr.flips += 1
        # a young tracklet (born on its first torso yaw, 2 % of which are flipped) turns sooner
        if tr.flips >= (self.flip_confirm - 1 if tr.hits <= self.flip_confirm + 1 else self.flip_confirm):
            tr.y[0] = wrap_angle(tr.y[0] + np.pi)
            tr.y[1] = 0.0
            tr.flips = 0
            return z
        return float(wrap_angle(z + np.pi))  # this view is flipped
