"""People who do not walk, for the perception bench's `not_walking` scenario.

Hospital hallways are not only walked through: people stand and talk, turn on the
spot, bend over a bed or a trolley, step sideways past one. Their torso does not
face where they move (or they do not move), so a yaw estimate that leans on the
walking direction is wrong for them; here the truth yaw is where the torso faces.

Roles (cycled over the people, `ROLES`):

- `talk`: two people standing 1.0-1.4 m apart facing each other (+-15 deg), the torso
  swaying +-8 deg about that (periods 3-6 s), an occasional slow half turn towards the
  hallway (30-60 deg, held 2-4 s);
- `turn`: turning on the spot at 0.6-1.5 rad/s for 1-3 s, then still for 1-3 s, in a
  random sense each time (small steps: gait at 0.2 m/s, no displacement);
- `bend`: facing a bed or trolley at the wall, bending forward 35-65 deg over 1 s,
  held 3-6 s, up again over 1 s, standing 2-4 s;
- `side`: facing across the hallway and stepping sideways along it at 0.3-0.5 m/s,
  back and forth over 1.0-2.0 m, pausing 1-2 s at each end.

Places are drawn in the covered hallway (corridor A, x in [1.5, 14] m, and corridor B,
y in [2, 9] m), at least 1.6 m from anyone else's. Seeded and deterministic; the result
is a `sim.walkers.WalkRecording` like the walkers'.
"""

from __future__ import annotations

import numpy as np

from sim.skeleton import advance_phase, pose_joints, sample_bodies
from sim.walkers import WalkRecording, clamp_to_free_space

ROLES = ("talk", "talk", "turn", "bend", "side", "turn", "bend", "side")
_SPOTS = np.array([[1.5, 14.0, -1.2, 1.2], [12.9, 15.6, 2.0, 9.0]])  # [x0, x1, y0, y1] places are drawn in


def _wrap(a):
    return np.angle(np.exp(1j * np.asarray(a, dtype=float)))


def _place(rng: np.random.Generator, taken: list[np.ndarray], min_sep: float = 1.6) -> np.ndarray:
    for _ in range(500):
        r = _SPOTS[0] if rng.random() < 0.7 else _SPOTS[1]
        p = np.array([rng.uniform(r[0], r[1]), rng.uniform(r[2], r[3])])
        if all(np.linalg.norm(p - q) >= min_sep for q in taken):
            return p
    raise ValueError("could not place the people apart; use fewer")


def _corridor_axis(p: np.ndarray) -> float:
    """Direction (rad) along the hallway at p: x in corridor A, y in corridor B."""
    return 0.0 if p[1] < 1.75 else np.pi / 2


def _wall_facing(p: np.ndarray) -> float:
    """Facing the nearer long wall at p (where a bed or trolley would stand)."""
    if p[1] < 1.75:
        return np.pi / 2 if p[1] > 0 else -np.pi / 2
    return 0.0 if p[0] > 14.25 else np.pi


def record_non_walkers(n: int, duration_s: float, dt: float, seed: int = 0) -> WalkRecording:
    """n people who do not walk (see module docstring), sampled every dt for duration_s."""
    if n < 1:
        raise ValueError(f"need at least one person, got n={n}")
    rng = np.random.default_rng(seed)
    body = sample_bodies(n, rng)
    roles = [ROLES[i % len(ROLES)] for i in range(n)]
    steps = int(round(duration_s / dt))
    pos = np.zeros((n, 2))
    base_yaw = np.zeros(n)
    taken: list[np.ndarray] = []
    i = 0
    while i < n:
        p = _place(rng, taken, 2.6 if roles[i] == "talk" else 1.6)
        if roles[i] == "talk" and i + 1 < n and roles[i + 1] == "talk":
            ax = _corridor_axis(p) + rng.uniform(-0.6, 0.6)
            d = rng.uniform(1.0, 1.4)
            q = clamp_to_free_space((p + d * np.array([np.cos(ax), np.sin(ax)]))[None])[0]
            pos[i], pos[i + 1] = p, q
            base_yaw[i] = np.arctan2(*(q - p)[::-1]) + rng.uniform(-0.26, 0.26)
            base_yaw[i + 1] = np.arctan2(*(p - q)[::-1]) + rng.uniform(-0.26, 0.26)
            taken += [p, q]
            i += 2
            continue
        pos[i] = p
        taken.append(p)
        base_yaw[i] = {"turn": rng.uniform(-np.pi, np.pi), "bend": _wall_facing(p),
                       "side": _wall_facing(p) + np.pi, "talk": rng.uniform(-np.pi, np.pi)}[roles[i]]
        i += 1
    # per-person schedule state
    yaw = base_yaw.copy()
    bend = np.zeros(n)
    phase = rng.uniform(0, 2 * np.pi, n)
    sway_period = rng.uniform(3.0, 6.0, n)
    sway_phase = rng.uniform(0, 2 * np.pi, n)
    until = rng.uniform(0.5, 2.5, n)     # end of the current action
    action = np.zeros(n)                 # turn: rate (rad/s); bend: target angle; side: velocity (m/s); talk: offset
    side_home = pos.copy()
    side_span = rng.uniform(1.0, 2.0, n)
    side_dir = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    t_arr = np.arange(steps) * dt
    joints = np.empty((steps, n, 17, 3))
    out_pos = np.empty((steps, n, 2))
    out_yaw = np.empty((steps, n))
    for k, t in enumerate(t_arr):
        gait = np.zeros(n)
        for j, role in enumerate(roles):
            if role == "talk":
                if t >= until[j]:
                    if action[j] == 0.0 and rng.random() < 0.35:
                        action[j] = rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.05)
                        until[j] = t + rng.uniform(2.0, 4.0)
                    else:
                        action[j] = 0.0
                        until[j] = t + rng.uniform(3.0, 8.0)
                target = base_yaw[j] + action[j] + np.radians(8.0) * np.sin(2 * np.pi * t / sway_period[j] + sway_phase[j])
                yaw[j] = yaw[j] + np.clip(_wrap(target - yaw[j]), -1.0 * dt, 1.0 * dt)
            elif role == "turn":
                if t >= until[j]:
                    if action[j] == 0.0:
                        action[j] = rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 1.5)
                        until[j] = t + rng.uniform(1.0, 3.0)
                    else:
                        action[j] = 0.0
                        until[j] = t + rng.uniform(1.0, 3.0)
                yaw[j] = yaw[j] + action[j] * dt
                gait[j] = 0.2 if action[j] != 0.0 else 0.0
            elif role == "bend":
                if t >= until[j]:
                    if action[j] == 0.0:
                        action[j] = rng.uniform(np.radians(35), np.radians(65))
                        until[j] = t + 1.0 + rng.uniform(3.0, 6.0)
                    else:
                        action[j] = 0.0
                        until[j] = t + 1.0 + rng.uniform(2.0, 4.0)
                bend[j] = bend[j] + np.clip(action[j] - bend[j], -0.9 * dt, 0.9 * dt)
            else:  # side
                axis = np.array([np.cos(_corridor_axis(side_home[j])), np.sin(_corridor_axis(side_home[j]))])
                off = float((pos[j] - side_home[j]) @ axis)
                if t >= until[j] and action[j] == 0.0:
                    action[j] = rng.uniform(0.3, 0.5)
                if action[j] != 0.0:
                    step = side_dir[j] * action[j] * dt
                    if abs(off + step) >= side_span[j] / 2:
                        side_dir[j] = -side_dir[j]
                        action[j] = 0.0
                        until[j] = t + rng.uniform(1.0, 2.0)
                    else:
                        pos[j] = clamp_to_free_space((pos[j] + step * axis)[None])[0]
                        gait[j] = 0.3
        yaw = _wrap(yaw)
        joints[k] = pose_joints(pos, yaw, gait, phase, body, bend=bend)
        out_pos[k] = pos
        out_yaw[k] = yaw
        phase = advance_phase(phase, gait, body, dt)
    return WalkRecording(t_arr, joints, out_pos, out_yaw, body.stature.copy())
