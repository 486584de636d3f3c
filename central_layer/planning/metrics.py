"""Planning metrics of one run (pure functions of recorded trajectories).

Inputs: t ``(T,)`` [s], robot ``(T, 3)`` poses, humans ``(T, H, 3)`` [x, y, yaw] (NaN where
absent), robot length/width and the human disc radius.
- clearance: min over time and humans of the border-to-border distance between the
  robot rectangle and the human disc (rectangle-point distance - radius);
- collisions: number of contact episodes (clearance <= 0 entered) over all humans;
- contacts: a person's disc entering the footprint, one per person per approach (a new contact
  with the same person only after the clearance rose above CONTACT_RELEASE_M again);
  moving_contacts: those at whose start the bed moved faster than MOVING_MPS (its CG speed over
  the last SPEED_WINDOW_S); avoidable_contacts: moving contacts with a person who had been
  present (in view) for at least IN_VIEW_S before the contact started;
- reached: the goal was reached; success: reached with no moving contact and no wall contact;
- stopped_time_s: time with the bed's CG speed below MOVING_MPS;
- distance: path length of the CG; time: t at arrival (or the run's end);
- intimate/personal time: time with the clearance to the nearest human < 0.45 m / < 1.2 m;
- min time-to-collision: smallest tau in [0, horizon] at which, with both keeping their
  current velocities (the robot translating), the rectangle and disc touch;
- path irregularity: (total absolute course change - |net course change|) / distance [rad/m];
- jerk: RMS of the third derivative of the CG position [m/s^3].
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from schemas.geometry import rect_point_distance, wrap_angle

INTIMATE_M = 0.45
PERSONAL_M = 1.2
MOVING_MPS = 0.05        # a contact is a moving contact when the bed is faster than this [m/s]
IN_VIEW_S = 2.0          # ... and avoidable when the person had been in view this long [s]
CONTACT_RELEASE_M = 0.05  # a new contact with the same person needs the clearance back above this [m]
SPEED_WINDOW_S = 0.1     # the bed's speed at t: |p(t) - p(t - window)| / window
TTC_SAMPLE_S = 0.1       # time-to-collision is evaluated on a subsample of about this period [s] (~10 Hz)
_TINY_S = 1e-9           # a time step or window below this [s] is none (no division by it)


@dataclass
class RunMetrics:
    success: bool
    collisions: int
    clearance_m: float
    distance_m: float
    time_s: float
    intimate_time_s: float
    personal_time_s: float
    min_ttc_s: float
    path_irregularity: float
    jerk_rms: float
    contacts: int = 0
    moving_contacts: int = 0
    avoidable_contacts: int = 0
    reached: bool = False
    stopped_time_s: float = 0.0

    def as_dict(self) -> dict:
        return asdict(self)


def clearance_series(robot: np.ndarray, humans: np.ndarray, length: float, width: float, radius: float) -> np.ndarray:
    """Border-to-border distance per time and human ``(T, H)`` (inf where the human is absent)."""
    robot = np.asarray(robot, dtype=float)
    hum = np.asarray(humans, dtype=float)
    if hum.shape[1] == 0:
        return np.full((len(robot), 0), np.inf)
    present = np.isfinite(hum[..., :2]).all(-1)
    pts = np.where(present[..., None], hum[..., :2], 0.0)
    d = rect_point_distance(robot, length, width, pts) - radius
    return np.where(present, d, np.inf)


def collision_count(clear: np.ndarray) -> int:
    """Number of (time, human) contact episodes: transitions into clearance <= 0."""
    if clear.size == 0:
        return 0
    touch = clear <= 0.0
    starts = touch & ~np.vstack([np.zeros((1, touch.shape[1]), bool), touch[:-1]])
    return int(starts.sum())


def speed_series(t: np.ndarray, robot: np.ndarray, window: float = SPEED_WINDOW_S) -> np.ndarray:
    """CG speed ``(T,)`` [m/s]: v(t) = |p(t) - p(t - w)| / w with p interpolated (w shrinks at the start)."""
    t = np.asarray(t, float)
    p = np.asarray(robot, float)[:, :2]
    if len(t) < 2:
        return np.zeros(len(t))
    tb = np.maximum(t - window, t[0])
    w = t - tb
    pb = np.stack([np.interp(tb, t, p[:, 0]), np.interp(tb, t, p[:, 1])], 1)
    v = np.linalg.norm(p - pb, axis=1) / np.maximum(w, _TINY_S)
    v[w <= _TINY_S] = 0.0
    if len(t) > 1:
        v[0] = v[1]
    return v


@dataclass
class ContactEvent:
    """One contact: sample index, time [s], human column, bed speed at its start [m/s], how long the
    person had been in view [s]; moving / avoidable as in the module docstring."""

    index: int
    t: float
    human: int
    speed_mps: float
    in_view_s: float
    moving: bool
    avoidable: bool


def contact_events(t: np.ndarray, robot: np.ndarray, clear: np.ndarray,
                   release_m: float = CONTACT_RELEASE_M) -> list[ContactEvent]:
    """Contacts (module docstring) from clearance ``(T, H)`` (inf where absent), in time order."""
    t = np.asarray(t, float)
    if clear.size == 0 or len(t) == 0:
        return []
    speed = speed_series(t, robot)
    present = np.isfinite(clear)
    events = []
    for h in range(clear.shape[1]):
        armed, since = True, None
        for i in range(len(t)):
            if not present[i, h]:
                since, armed = None, True
                continue
            if since is None:
                since = t[i]
            c = clear[i, h]
            if armed and c <= 0.0:
                seen = float(t[i] - since)
                moving = bool(speed[i] > MOVING_MPS)
                events.append(ContactEvent(i, float(t[i]), h, float(speed[i]), seen, moving,
                                           moving and seen >= IN_VIEW_S))
                armed = False
            elif not armed and c > release_m:
                armed = True
    return sorted(events, key=lambda e: (e.index, e.human))


def min_time_to_collision(t, robot, humans, length, width, radius, horizon: float = 10.0, dtau: float = 0.1) -> float:
    """Smallest predicted time-to-contact over the run (inf if none within ``horizon``)."""
    t = np.asarray(t, float)
    if len(t) < 2 or humans.shape[1] == 0:
        return float("inf")
    dt = np.gradient(t)
    rv = np.gradient(robot[:, :2], axis=0) / dt[:, None]                       # (T,2)
    hum = np.asarray(humans, float)
    hv = np.gradient(hum[..., :2], axis=0) / dt[:, None, None]                 # (T,H,2) (NaN near gaps)
    taus = np.arange(0.0, horizon + _TINY_S, dtau)
    best = np.inf
    for i in range(len(t)):
        ok = np.isfinite(hum[i, :, :2]).all(-1) & np.isfinite(hv[i]).all(-1)
        if not ok.any():
            continue
        rel = hum[i, ok, None, :2] + (hv[i, ok, None, :] - rv[i]) * taus[None, :, None]     # (h,K,2)
        pose = np.broadcast_to(robot[i], (ok.sum(), 3))
        d = rect_point_distance(pose, length, width, rel) - radius                          # (h,K)
        hit = d <= 0
        if hit.any():
            first = np.where(hit.any(1), np.argmax(hit, 1), len(taus))
            best = min(best, float(taus[first.min()]) if first.min() < len(taus) else np.inf)
    return best


def path_irregularity(robot: np.ndarray, step: float = 0.1) -> float:
    """(sum |course change| - |net course change|) / distance, the path resampled every ``step`` metres."""
    p = np.asarray(robot, float)[:, :2]
    ln = np.linalg.norm(np.diff(p, axis=0), axis=1)
    dist = float(ln.sum())
    if dist < 3 * step:
        return 0.0
    s = np.concatenate([[0.0], np.cumsum(ln)])
    g = np.arange(0.0, dist, step)
    q = np.stack([np.interp(g, s, p[:, 0]), np.interp(g, s, p[:, 1])], 1)
    seg = np.diff(q, axis=0)
    course = np.arctan2(seg[:, 1], seg[:, 0])
    dc = wrap_angle(np.diff(course))
    return float((np.abs(dc).sum() - abs(dc.sum())) / dist)


def jerk_rms(t: np.ndarray, robot: np.ndarray, dt: float = 0.1) -> float:
    """RMS of d^3 p / dt^3 by finite differences on the path resampled every ``dt`` seconds."""
    t = np.asarray(t, float)
    if len(t) < 4 or t[-1] - t[0] < 4 * dt:
        return 0.0
    g = np.arange(t[0], t[-1], dt)
    robot = np.stack([np.interp(g, t, robot[:, 0]), np.interp(g, t, robot[:, 1])], 1)
    t = g
    v = np.gradient(robot[:, :2], t, axis=0)
    a = np.gradient(v, t, axis=0)
    j = np.gradient(a, t, axis=0)
    return float(np.sqrt(np.mean(np.sum(j * j, axis=1))))


def run_metrics(t, robot, humans, length, width, radius, *, reached: bool, wall_contact: bool = False) -> RunMetrics:
    """All metrics of one run; success = reached the goal with no moving contact and no wall contact."""
    t = np.asarray(t, float)
    robot = np.asarray(robot, float)
    humans = np.asarray(humans, float).reshape(len(t), -1, 3)
    clear = clearance_series(robot, humans, length, width, radius)
    nearest = clear.min(1) if clear.shape[1] else np.full(len(t), np.inf)
    dt = np.diff(t, append=t[-1]) if len(t) > 1 else np.zeros(len(t))
    coll = collision_count(clear)
    events = contact_events(t, robot, clear)
    moving = sum(e.moving for e in events)
    speed = speed_series(t, robot)
    finite = nearest[np.isfinite(nearest)]
    # time-to-collision on a ~10 Hz subsample (velocities by finite differences of positions)
    step = max(int(round(TTC_SAMPLE_S / max(float(np.median(np.diff(t))), _TINY_S))), 1) if len(t) > 1 else 1
    sub = slice(None, None, step)
    return RunMetrics(
        success=bool(reached and moving == 0 and not wall_contact),
        collisions=coll,
        clearance_m=float(finite.min()) if finite.size else float("inf"),
        distance_m=float(np.linalg.norm(np.diff(robot[:, :2], axis=0), axis=1).sum()),
        time_s=float(t[-1] - t[0]) if len(t) else 0.0,
        intimate_time_s=float(dt[nearest < INTIMATE_M].sum()),
        personal_time_s=float(dt[nearest < PERSONAL_M].sum()),
        min_ttc_s=min_time_to_collision(t[sub], robot[sub], humans[sub], length, width, radius),
        path_irregularity=path_irregularity(robot),
        jerk_rms=jerk_rms(t, robot),
        contacts=len(events),
        moving_contacts=int(moving),
        avoidable_contacts=int(sum(e.avoidable for e in events)),
        reached=bool(reached),
        stopped_time_s=float(dt[speed < MOVING_MPS].sum()),
    )
