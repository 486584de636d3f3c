"""Recorded walkers for `sapcope bench delay --pedestrians CSV`: windows of a crowd recording
placed in the hallway's coverage.

A window is a strip of the recording, `CORRIDOR_LENGTH_M` x `CORRIDOR_WIDTH_M`, over
`window_s` seconds, translated (not rotated, not scaled) onto corridor A of the
built-in hallway (x in [0, 16] m, y in [-1.75, 1.75] m), which both nodes cover; in the
bundled ETH recording (`sim/data/crowds/eth.csv`, see its README) people walk mostly
along its x axis, so the strip's long side follows x. A person is in the world while
their recorded position is inside the strip, at least `WALL_MARGIN_M` from its long sides
(no one walks through a wall); elsewhere their position is NaN (absent: not rendered,
not scored).

Between annotations (0.667 s apart in ETH) each contiguous piece of a person's
track is interpolated by a cubic spline through the recorded positions
(`scipy.interpolate.CubicSpline`, natural ends), so speed and heading change
smoothly as the recorded ones do rather than stepping every annotation; heading =
direction of the spline's velocity (held while slower than `STILL_SPEED`), the torso
faces it. Pieces shorter than two annotations are dropped.

Windows are chosen greedily: all strips whose lateral offset is on a
`LATERAL_STEP_M` grid and whose start time is on a `window_s / 4` grid are ranked by
person-seconds inside them, and the best ones that do not overlap in time are taken.
The windows follow one another with `GAP_S` of empty hallway between them (tracks
of the last window die out before the next begins), in one `World` of
`P = sum of the windows' people` (every person appears in one window only).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline, make_smoothing_spline

from sim.truth_world import World
from sim.ped_replay import read_pedestrian_csv

DEFAULT_CSV = Path(__file__).resolve().parent.parent / "sim" / "data" / "crowds" / "eth.csv"
CORRIDOR_X0, CORRIDOR_LENGTH_M = 0.0, 16.0
CORRIDOR_WIDTH_M = 3.5
WALL_MARGIN_M = 0.3
LATERAL_STEP_M = 0.5
GAP_S = 3.0
STILL_SPEED = 0.15
MIN_SMOOTH = 5


@dataclass(frozen=True)
class Window:
    """A window of the recording: recording time [t0, t0 + duration], strip x in [x0, x0 + 16],
    y in [yc - 1.75, yc + 1.75] (recording frame); `person_s` person-seconds inside it."""

    t0: float
    duration: float
    x0: float
    yc: float
    person_s: float


def _inside(x: np.ndarray, y: np.ndarray, x0: float, yc: float) -> np.ndarray:
    half = CORRIDOR_WIDTH_M / 2 - WALL_MARGIN_M
    return (x >= x0) & (x <= x0 + CORRIDOR_LENGTH_M) & (np.abs(y - yc) <= half)


def choose_windows(tracks: dict[int, np.ndarray], n_windows: int, window_s: float) -> list[Window]:
    """The `n_windows` busiest non-overlapping windows (see module docstring)."""
    allr = np.concatenate(list(tracks.values()))
    t_lo, t_hi = float(allr[:, 0].min()), float(allr[:, 0].max())
    x_lo, x_hi = float(np.percentile(allr[:, 1], 2)), float(np.percentile(allr[:, 1], 98))
    x0 = 0.5 * (x_lo + x_hi) - CORRIDOR_LENGTH_M / 2  # the strip centred on where people are along x
    step = np.median(np.concatenate([np.diff(tr[:, 0]) for tr in tracks.values()]))
    y_grid = np.arange(np.percentile(allr[:, 2], 2), np.percentile(allr[:, 2], 98) + 1e-9, LATERAL_STEP_M)
    t_grid = np.arange(t_lo, t_hi - window_s + 1e-9, window_s / 4)
    cands = []
    for yc in y_grid:
        inside = _inside(allr[:, 1], allr[:, 2], x0, yc)
        for t0 in t_grid:
            in_t = (allr[:, 0] >= t0) & (allr[:, 0] <= t0 + window_s)
            cands.append(Window(float(t0), window_s, float(x0), float(yc), float(np.sum(inside & in_t) * step)))
    cands.sort(key=lambda w: -w.person_s)
    chosen: list[Window] = []
    for w in cands:
        if len(chosen) == n_windows:
            break
        if all(abs(w.t0 - c.t0) >= window_s for c in chosen):
            chosen.append(w)
    return sorted(chosen, key=lambda w: w.t0)


def _pieces(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs [a, b) of True in a 1-D bool array."""
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _smooth(ts: np.ndarray, xy: np.ndarray, t: np.ndarray, smooth: bool) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 2) and velocities (n, 2) at t of the track piece (ts (m,), xy (m, 2)).

    smooth: a cubic smoothing spline per coordinate (`scipy.interpolate.make_smoothing_spline`,
    its penalty chosen by generalised cross-validation: no tuning here), which removes the
    annotation noise (clicked positions, a few cm) that an interpolating spline turns into
    heading wobble between annotations; pieces of fewer than `MIN_SMOOTH` annotations and
    smooth=False: the interpolating natural cubic spline."""
    if smooth and ts.size >= MIN_SMOOTH:
        sp = [make_smoothing_spline(ts, xy[:, c]) for c in range(2)]
        return (np.stack([s(t) for s in sp], -1), np.stack([s.derivative()(t) for s in sp], -1))
    spline = CubicSpline(ts, xy, bc_type="natural")
    return spline(t), spline(t, 1)


def recorded_world(path: str | Path = DEFAULT_CSV, n_windows: int = 3, window_s: float = 40.0,
                   dt: float = 0.01, smooth: bool = True) -> tuple[World, list[Window]]:
    """World (positions NaN where a person is absent) of the chosen windows, and the windows."""
    tracks = read_pedestrian_csv(path)
    windows = choose_windows(tracks, n_windows, window_s)
    if not windows:
        raise ValueError(f"{path}: no {window_s:.0f} s window of the recording fits")
    total = sum(w.duration for w in windows) + GAP_S * (len(windows) + 1)
    t = np.arange(int(round(total / dt)) + 1) * dt
    pos_l, vel_l = [], []
    start = GAP_S
    for w in windows:
        for tr in tracks.values():
            sel = (tr[:, 0] >= w.t0) & (tr[:, 0] <= w.t0 + w.duration)
            sel &= _inside(tr[:, 1], tr[:, 2], w.x0, w.yc)
            p = np.full((t.size, 2), np.nan)
            v = np.full((t.size, 2), np.nan)
            used = False
            for a, b in _pieces(sel):
                if b - a < 2:
                    continue
                seg = tr[a:b]
                xy = seg[:, 1:] - np.array([w.x0 - CORRIDOR_X0, w.yc])
                ts = seg[:, 0] - w.t0 + start
                k = (t >= ts[0]) & (t <= ts[-1])
                p[k], v[k] = _smooth(ts, xy, t[k], smooth)
                # between annotations the spline may leave the strip by a few cm: absent there too
                off = k & ~_inside(p[:, 0], p[:, 1], CORRIDOR_X0, 0.0)
                p[off], v[off] = np.nan, np.nan
                used = True
            if used:
                pos_l.append(p)
                vel_l.append(v)
        start += w.duration + GAP_S
    pos = np.stack(pos_l, 1)  # (T, P, 2)
    vel = np.stack(vel_l, 1)
    yaw = np.full(pos.shape[:2], np.nan)
    for j in range(pos.shape[1]):
        h = np.nan
        for k in np.flatnonzero(np.isfinite(pos[:, j, 0])):
            if k and not np.isfinite(pos[k - 1, j, 0]):
                h = np.nan
            sp = float(np.hypot(*vel[k, j]))
            if sp >= STILL_SPEED or not np.isfinite(h):
                h = float(np.arctan2(vel[k, j, 1], vel[k, j, 0]))
            yaw[k, j] = h
    return World(t, pos, yaw, vel), windows
