"""The truth of a simulated hallway as a time series, and the delay bench's walkers.

`World` holds the true people sampled every dt (positions, torso yaw, velocity) and
interpolates them at any time; `simulate_world` fills one with people walking the
L-shaped hallway's centreline in lanes (the walkers of `sapcope bench delay`;
`sim.recorded_world` fills one from a crowd recording instead). Node detections of
a `World` are made by `sim.node_detections`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.geometry import wrap_angle


@dataclass(frozen=True)
class World:
    """Truth sampled at dt: t (T,), position (T, P, 2), yaw (T, P), velocity (T, P, 2)."""

    t: np.ndarray
    position: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Truth at time t, linearly interpolated between samples (yaw along the shorter arc)."""
        dt = self.t[1] - self.t[0]
        u = float(np.clip((t - self.t[0]) / dt, 0.0, len(self.t) - 1.0))
        k = min(int(u), len(self.t) - 2)
        w = u - k
        pos = (1.0 - w) * self.position[k] + w * self.position[k + 1]
        yaw = wrap_angle(self.yaw[k] + w * wrap_angle(self.yaw[k + 1] - self.yaw[k]))
        return pos, yaw


_CENTRELINE = np.array([[0.8, 0.0], [14.25, 0.0], [14.25, 9.2]])


def _dense_polyline(pts: np.ndarray, step: float = 0.02, corner_r: float = 1.2) -> np.ndarray:
    """Centreline sampled every `step` m with the corner rounded to radius `corner_r`."""
    a, c, b = pts
    d1 = (c - a) / np.linalg.norm(c - a)
    d2 = (b - c) / np.linalg.norm(b - c)
    p1, p2 = c - d1 * corner_r, c + d2 * corner_r
    seg1 = a + np.outer(np.arange(0, np.linalg.norm(p1 - a), step), d1)
    ang0 = np.arctan2(d1[1], d1[0]) + np.pi / 2  # left turn: centre on the left
    centre = p1 + corner_r * np.array([-d1[1], d1[0]])
    th = np.arange(0, np.pi / 2, step / corner_r)
    arc = centre + corner_r * np.stack([np.cos(ang0 - np.pi + th), np.sin(ang0 - np.pi + th)], -1)
    seg2 = p2 + np.outer(np.arange(0, np.linalg.norm(b - p2), step), d2)
    return np.vstack([seg1, arc, seg2, b[None]])


def simulate_world(n_people: int, duration_s: float, seed: int, dt: float = 0.01) -> World:
    """Pedestrians walking the L-shaped hallway, sampled every dt.

    Each person walks the hallway centreline in their own lane at their own
    preferred speed (N(1.2, 0.15) m/s), steering with pure pursuit towards a
    point 2 m ahead in the lane (turn rate <= 1.5 rad/s), changes lane now and
    then, stops now and then for 1-3 s, and at the end of the hallway turns
    around (a slow U-turn) into a new lane. People walking both ways meet
    and pass each other. Heading = walking direction (the torso faces it).
    """
    rng = np.random.default_rng(seed)
    line = _dense_polyline(_CENTRELINE)
    tang = np.gradient(line, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    normal = np.stack([-tang[:, 1], tang[:, 0]], -1)
    L = line.shape[0]
    P = n_people
    idx = rng.integers(int(0.05 * L), int(0.95 * L), P)
    direction = np.where(rng.random(P) < 0.5, 1, -1)
    lane = rng.uniform(-0.9, 0.9, P)
    pos = line[idx] + lane[:, None] * normal[idx]
    heading = np.arctan2(tang[idx, 1] * direction, tang[idx, 0] * direction)
    pref = np.clip(rng.normal(1.2, 0.15, P), 0.8, 1.6)
    speed = pref.copy()
    stop_until = np.full(P, -1.0)
    T = int(round(duration_s / dt)) + 1
    out_p = np.empty((T, P, 2))
    out_y = np.empty((T, P))
    out_v = np.empty((T, P, 2))
    look = int(2.0 / 0.02)
    for k in range(T):
        t = k * dt
        # nearest centreline sample (searched near the last one)
        for i in range(P):
            lo, hi = max(0, idx[i] - 30), min(L, idx[i] + 31)
            idx[i] = lo + int(np.argmin(np.sum((line[lo:hi] - pos[i]) ** 2, axis=1)))
        at_end = ((direction > 0) & (idx >= L - 1 - 15)) | ((direction < 0) & (idx <= 15))
        direction = np.where(at_end, -direction, direction)
        lane = np.where(at_end, rng.uniform(-0.9, 0.9, P), lane)
        # occasional lane change and stop
        lane = np.where(rng.random(P) < dt / 15.0, rng.uniform(-0.9, 0.9, P), lane)
        start_stop = (rng.random(P) < dt / 25.0) & (stop_until < t)
        stop_until = np.where(start_stop, t + rng.uniform(1.0, 3.0, P), stop_until)
        j = np.clip(idx + direction * look, 0, L - 1)
        target = line[j] + lane[:, None] * normal[j]
        err = np.angle(np.exp(1j * (np.arctan2(target[:, 1] - pos[:, 1], target[:, 0] - pos[:, 0]) - heading)))
        turn = np.clip(2.0 * err, -1.5, 1.5)
        want = np.where(stop_until > t, 0.0, pref * np.clip(1.0 - np.abs(err) / 2.0, 0.35, 1.0))
        speed = speed + np.clip(want - speed, -1.5 * dt, 1.0 * dt)  # decelerate <= 1.5, accelerate <= 1 m/s^2
        heading = np.angle(np.exp(1j * (heading + np.where(speed > 0.05, turn, 0.0) * dt)))
        vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        out_p[k], out_y[k], out_v[k] = pos, heading, vel
        pos = pos + vel * dt
    return World(np.arange(T) * dt, out_p, out_y, out_v)

