"""People walking along the L-shaped hallway, for the perception bench.

Each walker follows the hallway centreline (corridor A along x, then the left
turn into corridor B) in one direction, offset into a lane (pulled towards the path
where the lane would leave the free space, at the L's inner corner), at its own speed;
its body turns towards where it walks at up to `MAX_WALK_YAW_RATE`;
near the end of the path (0.3 to `END_MARGIN_MAX` m before it, drawn at every turn) it
slows, turns on the spot and walks back in a new lane. Corners are rounded (Chaikin corner cutting), so headings turn
smoothly. People coming towards each other shift their lane to pass
(a simple lateral avoidance), so they pass each other close by, which is what
stresses occlusion and association; two bodies are pushed apart when their centres come
closer than `MIN_SEPARATION` (people do not walk through each other). Seeded and deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.skeleton import Body, advance_phase, pose_joints, sample_bodies

# Centreline of the shared hallway (PLAN.md): corridor A y in [-1.75, 1.75],
# corridor B x in [12.5, 16] turning left at the end.
CENTRELINE = np.array([[0.6, 0.0], [14.25, 0.0], [14.25, 9.4]])
FREE_SPACE = np.array([[0.0, 16.0, -1.75, 1.75], [12.5, 16.0, -1.75, 10.0]])  # [x0, x1, y0, y1]
WALL_MARGIN = 0.3  # a body's half width: walkers keep this far from the walls
MIN_SEPARATION = 0.45  # m between two walkers' centres (two bodies' half widths)
MAX_PUSH = 0.08  # m per step by which _keep_apart moves a walker at most
END_MARGIN_MAX = 2.5  # m: walkers turn round between 0.3 m and this far before the end of the path
MAX_WALK_YAW_RATE = 3.0  # rad/s: how fast a walking body turns towards where it walks


def _fit_lane(pos: np.ndarray, normal: np.ndarray, lane: np.ndarray, iters: int = 12) -> np.ndarray:
    """The lane offsets (P,) shrunk towards the path so that pos + lane normal stays in the free space.

    Where the rounded path cuts the L's inner corner, an offset into the corner would put the
    walker into the wall; clamping it back (nearest free point) made it jump up to 1.3 m in one
    step between the two corridors' walls (and its heading by up to 90 deg). Bisection on the
    factor f in [0, 1] of the largest offset f lane that is inside; the path itself is inside."""
    pt = pos + lane[:, None] * normal
    out = np.linalg.norm(clamp_to_free_space(pt) - pt, axis=1) > 1e-9
    if not out.any():
        return lane
    lo, hi = np.zeros(int(out.sum())), np.ones(int(out.sum()))
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        q = pos[out] + (mid * lane[out])[:, None] * normal[out]
        ok = np.linalg.norm(clamp_to_free_space(q) - q, axis=1) <= 1e-9
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    lane = lane.copy()
    lane[out] = lo * lane[out]
    return lane


def clamp_to_free_space(xy: np.ndarray, rects: np.ndarray = FREE_SPACE, margin: float = WALL_MARGIN) -> np.ndarray:
    """Move points (P, 2) to the nearest point at least `margin` inside the union of rects."""
    best = None
    best_d = None
    for x0, x1, y0, y1 in rects:
        c = np.stack([np.clip(xy[:, 0], x0 + margin, x1 - margin), np.clip(xy[:, 1], y0 + margin, y1 - margin)], -1)
        d = np.linalg.norm(c - xy, axis=1)
        if best is None:
            best, best_d = c, d
        else:
            take = d < best_d
            best = np.where(take[:, None], c, best)
            best_d = np.minimum(d, best_d)
    return best


def _chaikin(points: np.ndarray, rounds: int = 5) -> np.ndarray:
    for _ in range(rounds):
        q = 0.75 * points[:-1] + 0.25 * points[1:]
        r = 0.25 * points[:-1] + 0.75 * points[1:]
        inner = np.empty((2 * len(q), 2))
        inner[0::2], inner[1::2] = q, r
        points = np.vstack([points[:1], inner, points[-1:]])
    return points


class _Path:
    """Arc-length parametrised smooth polyline with tangents and left normals."""

    def __init__(self, waypoints: np.ndarray) -> None:
        pts = _chaikin(np.asarray(waypoints, dtype=float))
        seg = np.diff(pts, axis=0)
        ln = np.linalg.norm(seg, axis=1)
        keep = ln > 1e-9
        pts = np.vstack([pts[:1], pts[1:][keep]])
        seg, ln = seg[keep], ln[keep]
        self.s = np.concatenate([[0.0], np.cumsum(ln)])
        self.pts = pts
        self.length = float(self.s[-1])
        tan = seg / ln[:, None]
        self.tan = np.vstack([tan, tan[-1:]])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(s, 0.0, self.length)
        x = np.interp(s, self.s, self.pts[:, 0])
        y = np.interp(s, self.s, self.pts[:, 1])
        tx = np.interp(s, self.s, self.tan[:, 0])
        ty = np.interp(s, self.s, self.tan[:, 1])
        n = np.hypot(tx, ty)
        return np.stack([x, y], -1), np.stack([tx / n, ty / n], -1)


@dataclass(frozen=True)
class WalkerState:
    """Snapshot of all walkers; arrays (P,) or (P, 2)."""

    position: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    velocity: np.ndarray
    phase: np.ndarray


class Walkers:
    """n people walking the hallway (see module docstring)."""

    def __init__(self, n: int, seed: int = 0, centreline: np.ndarray = CENTRELINE, max_lane: float = 1.05) -> None:
        if n < 1:
            raise ValueError(f"need at least one walker, got n={n}")
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.n = n
        self.body: Body = sample_bodies(n, rng)
        self.path = _Path(centreline)
        self.max_lane = max_lane
        self.pref_speed = np.clip(rng.normal(1.25, 0.15, n), 0.8, 1.7)
        self.direction = np.where(rng.random(n) < 0.5, 1.0, -1.0)  # +1 along the path, -1 back
        self.s = rng.uniform(0.5, self.path.length - 0.5, n)
        self.lane = rng.uniform(-0.8, 0.8, n)  # left of the walking direction (m)
        self.turning = np.zeros(n, dtype=bool)
        self.phase = rng.uniform(0.0, 2 * np.pi, n)
        self.speed = self.pref_speed.copy()
        pos, tan = self.path.at(self.s)
        self.heading = np.arctan2(tan[:, 1] * self.direction, tan[:, 0] * self.direction)
        self.turn_target = self.heading.copy()
        self._pos = clamp_to_free_space(pos + (self.lane * self.direction)[:, None] * np.stack([-tan[:, 1], tan[:, 0]], -1))
        self._vel = np.zeros((n, 2))
        self.end_margin = rng.uniform(0.3, END_MARGIN_MAX, n)  # turn this far before the path's end (m)

    def state(self) -> WalkerState:
        return WalkerState(self._pos.copy(), self.heading.copy(), self.speed.copy(), self._vel.copy(), self.phase.copy())

    def step(self, dt: float) -> WalkerState:
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        n = self.n
        # lateral avoidance: shift the lane away from people ahead coming closer
        pos, tan = self.path.at(self.s)
        fwd = tan * self.direction[:, None]
        rel = self._pos[None, :, :] - self._pos[:, None, :]  # (i, j) j relative to i
        ahead = np.einsum("ijk,ik->ij", rel, fwd)
        left = np.einsum("ijk,ik->ij", rel, np.stack([-fwd[:, 1], fwd[:, 0]], -1))
        closing = (ahead > 0.2) & (ahead < 3.0) & (np.abs(left) < 0.75)
        np.fill_diagonal(closing, False)
        push = np.where(closing, -np.sign(left + 1e-6) * (0.75 - np.abs(left)), 0.0).sum(axis=1)
        dlane = np.clip(push, -1.0, 1.0) * 0.6 * dt
        dlane[self.turning] = 0.0
        self.lane = np.clip(self.lane + dlane, -self.max_lane, self.max_lane)

        walking = ~self.turning
        self.speed = np.where(walking, self.pref_speed, 0.25)
        s_new = self.s + np.where(walking, self.direction * self.pref_speed * dt, 0.0)
        # the end of a walker's way: its own distance from the path's end (drawn anew at every turn),
        # so walkers do not all turn on the same spot (inside one another)
        at_end = walking & (((self.direction < 0) & (s_new <= self.end_margin))
                            | ((self.direction > 0) & (s_new >= self.path.length - self.end_margin)))
        s_new = np.clip(s_new, 0.3, self.path.length - 0.3)
        self.s = s_new
        pos, tan = self.path.at(self.s)
        normal = np.stack([-tan[:, 1], tan[:, 0]], -1)
        self.lane = _fit_lane(pos, normal * self.direction[:, None], self.lane)
        new_pos = pos + (self.lane * self.direction)[:, None] * normal
        new_pos = self._keep_apart(new_pos, normal, walking)
        vel = (new_pos - self._pos) / dt
        moving = walking & (np.linalg.norm(vel, axis=1) > 0.05)
        # the body turns towards the walking direction at <= MAX_WALK_YAW_RATE
        dh = np.angle(np.exp(1j * (np.arctan2(vel[:, 1], vel[:, 0]) - self.heading)))
        self.heading = np.where(moving, self.heading + np.clip(dh, -MAX_WALK_YAW_RATE * dt, MAX_WALK_YAW_RATE * dt),
                                self.heading)
        # start a turn at the end of the path: rotate on the spot by pi at 2 rad/s
        if np.any(at_end):
            self.turning |= at_end
            self.direction = np.where(at_end, -self.direction, self.direction)
            self.turn_target = np.where(at_end, self.heading + np.pi, self.turn_target)
            self.lane = np.where(at_end, self.rng.uniform(-0.8, 0.8, n), self.lane)
            self.end_margin = np.where(at_end, self.rng.uniform(0.3, END_MARGIN_MAX, n), self.end_margin)
        if np.any(self.turning):
            rem = np.angle(np.exp(1j * (self.turn_target - self.heading)))  # wrapped: heading is wrapped each step
            stepang = np.clip(rem, -2.0 * dt, 2.0 * dt)
            self.heading = np.where(self.turning, self.heading + stepang, self.heading)
            done = self.turning & (np.abs(rem) <= 2.0 * dt)
            self.turning &= ~done
            pos2, tan2 = self.path.at(self.s)
            n2 = np.stack([-tan2[:, 1], tan2[:, 0]], -1)
            target = pos2 + (self.lane * self.direction)[:, None] * n2
            # drift to the new lane while turning
            new_pos = np.where(self.turning[:, None] | done[:, None], self._pos + np.clip(target - self._pos, -0.3 * dt, 0.3 * dt), new_pos)
            vel = (new_pos - self._pos) / dt
            # walk on from where the turn ended (the drift need not have reached the new lane)
            off = np.einsum("ij,ij->i", new_pos - pos2, n2) * self.direction
            self.lane = np.where(done, np.clip(off, -self.max_lane, self.max_lane), self.lane)
        new_pos = clamp_to_free_space(new_pos)
        vel = (new_pos - self._pos) / dt
        self.heading = np.angle(np.exp(1j * self.heading))
        self._vel = vel
        self._pos = new_pos
        self.phase = advance_phase(self.phase, self.speed, self.body, dt)
        return self.state()

    def _keep_apart(self, new_pos: np.ndarray, normal: np.ndarray, walking: np.ndarray) -> np.ndarray:
        """Bodies do not overlap: walkers closer than MIN_SEPARATION (centre to centre) are pushed
        apart by half the shortfall each, p_i += (s - d_ij) / 2 (p_i - p_j) / d_ij (at most
        MAX_PUSH per step), and a walking
        one's lane follows the push (the lane shift of the avoidance above is gradual and can be
        blocked by a wall, and people then walked through each other)."""
        rel = new_pos[:, None, :] - new_pos[None, :, :]  # (i, j) p_i - p_j
        d = np.linalg.norm(rel, axis=-1)
        np.fill_diagonal(d, np.inf)
        close = d < MIN_SEPARATION
        if not close.any():
            return new_pos
        unit = rel / np.maximum(d, 1e-9)[..., None]
        unit = np.where((d < 1e-9)[..., None], np.array([0.0, 1.0]), unit)  # coincident: push sideways
        push = np.where(close[..., None], 0.5 * (MIN_SEPARATION - np.minimum(d, MIN_SEPARATION))[..., None] * unit,
                        0.0).sum(axis=1)
        n_push = np.linalg.norm(push, axis=1, keepdims=True)  # at most MAX_PUSH per step: no jumps
        push = push * np.minimum(1.0, MAX_PUSH / np.maximum(n_push, 1e-12))
        self.lane = np.where(walking, np.clip(self.lane + np.einsum("ij,ij->i", push, normal) * self.direction,
                                              -self.max_lane, self.max_lane), self.lane)
        return new_pos + push

    def joints(self, st: WalkerState | None = None) -> np.ndarray:
        st = self.state() if st is None else st
        return pose_joints(st.position, st.heading, st.speed, st.phase, self.body)


@dataclass(frozen=True)
class WalkRecording:
    """A recorded walk: t (T,), joints (T, P, 17, 3), position (T, P, 2), yaw (T, P), stature (P,)."""

    t: np.ndarray
    joints: np.ndarray
    position: np.ndarray
    yaw: np.ndarray
    stature: np.ndarray


def record_walk(n: int, duration_s: float, dt: float, seed: int = 0) -> WalkRecording:
    """Simulate n walkers for duration_s at step dt."""
    w = Walkers(n, seed)
    steps = int(round(duration_s / dt))
    t = np.arange(steps) * dt
    joints = np.empty((steps, n, 17, 3))
    pos = np.empty((steps, n, 2))
    yaw = np.empty((steps, n))
    st = w.state()
    for k in range(steps):
        if k:
            st = w.step(dt)
        joints[k] = w.joints(st)
        pos[k] = st.position
        yaw[k] = st.heading
    return WalkRecording(t, joints, pos, yaw, w.body.stature.copy())
