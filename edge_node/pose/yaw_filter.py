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


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, dtype=float)))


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
        tr.y[0] = _wrap(tr.y[0])
        tr.Py = Fy @ tr.Py @ Fy.T + self.yaw_accel_sigma**2 * np.outer(gy, gy)
        tr.t = t

    def _yaw_update(self, tr: _Track, z: float, r: float) -> None:
        S = tr.Py[0, 0] + r
        K = tr.Py[:, 0] / S
        tr.y = tr.y + K * _wrap(z - tr.y[0])
        tr.y[0] = _wrap(tr.y[0])
        tr.Py = tr.Py - np.outer(K, tr.Py[0, :])

    def update(self, t: float, position: np.ndarray, yaw: np.ndarray, yaw_var: np.ndarray):
        """Frame at time t: position (P, 2), torso yaw (P,), yaw_var (P,) -> fused (yaw (P,), yaw_var (P,))."""
        position = np.asarray(position, dtype=float).reshape(-1, 2)
        p = position.shape[0]
        self.tracks = [tr for tr in self.tracks if t - tr.seen <= self.max_age_s]
        for tr in self.tracks:
            self._predict(tr, t)
        assign = np.full(p, -1)
        if self.tracks and p:
            pred = np.array([tr.x[:2] for tr in self.tracks])
            D = np.linalg.norm(position[:, None] - pred[None], axis=-1)
            # cost = distance + assoc_yaw_m (1 - cos(yaw - track yaw)) / 2: two people passing
            # within a few cm of each other keep their tracklets (their yaws differ)
            ty = np.array([tr.y[0] for tr in self.tracks])
            C = D + self.assoc_yaw_m * 0.5 * (1.0 - np.cos(np.asarray(yaw, float)[:, None] - ty[None]))
            r, c = linear_sum_assignment(np.where(D <= self.gate_m, C, 1e6))
            ok = D[r, c] <= self.gate_m
            assign[r[ok]] = c[ok]
        out_yaw = np.array(yaw, dtype=float)
        out_var = np.array(yaw_var, dtype=float)
        new_tracks = []
        R = np.eye(2) * self.pos_sigma_m**2
        for i in range(p):
            rz = max(float(yaw_var[i]), self.min_yaw_var)
            if assign[i] < 0:
                tr = _Track(t, np.r_[position[i], 0.0, 0.0], np.diag([R[0, 0], R[1, 1], 1.0, 1.0]),
                            np.array([float(yaw[i]), 0.0]), np.diag([rz, 1.0]), seen=t)
                new_tracks.append(tr)
                continue
            tr = self.tracks[assign[i]]
            Hm = np.zeros((2, 4))
            Hm[0, 0] = Hm[1, 1] = 1.0
            S = Hm @ tr.P @ Hm.T + R
            K = tr.P @ Hm.T @ np.linalg.inv(S)
            tr.x = tr.x + K @ (position[i] - tr.x[:2])
            tr.P = (np.eye(4) - K @ Hm) @ tr.P
            tr.hits += 1
            tr.seen = t
            z = float(yaw[i])
            if abs(_wrap(z - tr.y[0])) > self.flip_gate:
                tr.flips += 1
                # a young tracklet (born on its first torso yaw, 2 % of which are flipped) turns sooner
                if tr.flips >= (self.flip_confirm - 1 if tr.hits <= self.flip_confirm + 1 else self.flip_confirm):
                    tr.y[0] = _wrap(tr.y[0] + np.pi)
                    tr.y[1] = 0.0
                    tr.flips = 0
                else:  # this view is flipped
                    z = float(_wrap(z + np.pi))
            else:
                tr.flips = 0
            self._yaw_update(tr, z, rz)
            v = tr.x[2:]
            speed = float(np.hypot(*v))
            heading = float(np.arctan2(v[1], v[0]))
            if tr.hits >= 3 and speed >= self.min_speed and abs(_wrap(heading - tr.y[0])) <= self.facing_gate:
                sv2 = float(np.trace(tr.P[2:, 2:])) / 2
                self._yaw_update(tr, heading, sv2 / speed**2 + self.facing_var)
            out_yaw[i] = tr.y[0]
            out_var[i] = tr.Py[0, 0]
            new_tracks.append(tr)
        # tracklets not seen in this frame coast until max_age_s (a missed detection or an
        # occluded frame must not restart a person's yaw from one torso measurement)
        kept = set(assign[assign >= 0].tolist())
        new_tracks += [tr for k, tr in enumerate(self.tracks) if k not in kept]
        self.tracks = new_tracks
        return out_yaw, out_var
