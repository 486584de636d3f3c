"""Replay of recorded pedestrian trajectories (people who do not react).

CSV with the header ``t,id,x,y`` (seconds, integer id, metres), any row order.
Recorded people are replayed as recorded, never refused for their shape; what
is unusual is counted in ``warnings`` (and by ``read_pedestrian_csv``):

- ``single_sample``: a person seen at one instant only is present for one sample
  period ``dt_rec`` (the file's median sampling interval) centred on that instant,
  standing still;
- ``duplicate_time``: several samples of one person at the same ``t``: their mean;
- ``gaps``: a pause longer than ``GAP_FACTOR * dt_rec`` between two samples of a
  person splits the track; the person is absent in between (as recorded);
- ``appeared_near_robot``: (at run time) a person who appeared within
  ``NEAR_ROBOT_M`` of the robot's footprint.

Within a track segment positions are linearly interpolated, velocity and heading
come from the interpolated motion (heading held while the person stands still).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from schemas.geometry import rect_point_distance

# A pause longer than this many sampling intervals between two samples is a gap in the track.
GAP_FACTOR = 3.0
# A person appearing this close to the robot's footprint (border to centre) is counted [m].
NEAR_ROBOT_M = 1.5


class ReplayFileError(ValueError):
    """The pedestrian CSV cannot be used; the message names the file, line and reason."""


def _dt_rec(tracks: dict[int, np.ndarray]) -> float:
    """Median sampling interval [s] over every person's consecutive samples (0.1 s if none)."""
    d = np.concatenate([np.diff(tr[:, 0]) for tr in tracks.values() if len(tr) > 1] or [np.zeros(0)])
    d = d[d > 0]
    return float(np.median(d)) if d.size else 0.1


def split_segments(tracks: dict[int, np.ndarray], dt_rec: float) -> tuple[list[tuple[int, np.ndarray]], dict]:
    """Tracks ``{id: (T, 3) [t, x, y]}`` -> segments [(id, (T_s, 3))] split at gaps > GAP_FACTOR dt_rec,
    and counts {"single_sample", "gaps"} (a segment of one sample is a single sample)."""
    segs, counts = [], {"single_sample": 0, "gaps": 0}
    for pid in sorted(tracks):
        tr = tracks[pid]
        cut = np.flatnonzero(np.diff(tr[:, 0]) > GAP_FACTOR * dt_rec) + 1
        counts["gaps"] += len(cut)
        for part in np.split(tr, cut):
            counts["single_sample"] += int(len(part) == 1)
            segs.append((int(pid), part))
    return segs, counts


class PedestrianReplay:
    """Recorded people. ``step(dt, ...)`` advances the clock; ``observe()`` like ``PedestrianSim``.

    ``tracks``: ``{id: (T_i, 3) [t, x, y]}`` sorted by t (T_i >= 1); ``t0``: start clock (default:
    the first sample); ``dt_rec``: sampling interval of the recording (default: the median)."""

    def __init__(self, tracks: dict[int, np.ndarray], t0: float | None = None, dt_rec: float | None = None,
                 warnings: dict | None = None):
        if not tracks:
            raise ReplayFileError("the replay holds no pedestrians")
        self.dt_rec = float(dt_rec) if dt_rec is not None else _dt_rec(tracks)
        segs, counts = split_segments(tracks, self.dt_rec)
        self.warnings = {"single_sample": 0, "duplicate_time": 0, "gaps": 0, "appeared_near_robot": 0}
        for k, v in {**counts, **(warnings or {})}.items():
            self.warnings[k] = max(self.warnings.get(k, 0), int(v))
        self.ids = np.array(sorted(tracks), dtype=np.int64)
        self._col = {int(i): j for j, i in enumerate(self.ids)}
        self.seg_id = np.array([self._col[pid] for pid, _ in segs], dtype=np.int64)   # (S,) column of each segment
        self.segs = [s for _, s in segs]
        half = 0.5 * self.dt_rec
        self.seg_first = np.array([s[0, 0] - (half if len(s) == 1 else 0.0) for s in self.segs])
        self.seg_last = np.array([s[-1, 0] + (half if len(s) == 1 else 0.0) for s in self.segs])
        self.t = float(min(s[0, 0] for s in self.segs)) if t0 is None else float(t0)
        self._heading = np.zeros(len(self.ids))
        for j in range(len(self.ids)):
            tr = tracks[int(self.ids[j])]
            d = tr[-1, 1:] - tr[0, 1:]
            self._heading[j] = np.arctan2(d[1], d[0]) if np.linalg.norm(d) > 1e-6 else 0.0
        self._was_present = np.zeros(len(self.ids), dtype=bool)
        # the world's pedestrian interface (sim.world_node.WorldModel): per column
        self.pos = np.zeros((len(self.ids), 2))
        self.vel = np.zeros((len(self.ids), 2))
        self.heading = self._heading.copy()
        self.active = np.zeros(len(self.ids), dtype=bool)
        self._refresh()

    @property
    def duration(self) -> float:
        return float(self.seg_last.max() - self.seg_first.min())

    @property
    def t_end(self) -> float:
        return float(self.seg_last.max())

    @staticmethod
    def load(path: str | Path) -> "PedestrianReplay":
        counts: dict = {}
        tracks = read_pedestrian_csv(path, counts)
        return PedestrianReplay(tracks, warnings=counts)

    def step(self, dt: float, robot_pose=None, robot_size=None, robot_velocity=None) -> None:
        """Advance the replay clock; the robot is ignored (recorded people do not react), except that
        people appearing within NEAR_ROBOT_M of its footprint are counted."""
        if not (dt > 0):
            raise ValueError(f"dt must be > 0, got {dt}")
        self.t += dt
        self._refresh()
        new = self.active & ~self._was_present
        if new.any() and robot_pose is not None:
            length, width = robot_size if robot_size is not None else (2.6, 1.0)
            d = rect_point_distance(np.asarray(robot_pose, float), length, width, self.pos[new])
            self.warnings["appeared_near_robot"] += int((d <= NEAR_ROBOT_M).sum())
        self._was_present = self.active.copy()

    def _refresh(self) -> None:
        """Positions, velocities, headings and presence of every person at ``self.t``."""
        t = self.t
        self.active[:] = False
        for s in np.flatnonzero((self.seg_first <= t) & (t <= self.seg_last)):
            j, tr = self.seg_id[s], self.segs[s]
            x = np.interp(t, tr[:, 0], tr[:, 1])
            y = np.interp(t, tr[:, 0], tr[:, 2])
            h = 0.05
            ta, tb = max(t - h, tr[0, 0]), min(t + h, tr[-1, 0])
            if tb - ta > 1e-9:
                vx = (np.interp(tb, tr[:, 0], tr[:, 1]) - np.interp(ta, tr[:, 0], tr[:, 1])) / (tb - ta)
                vy = (np.interp(tb, tr[:, 0], tr[:, 2]) - np.interp(ta, tr[:, 0], tr[:, 2])) / (tb - ta)
            else:
                vx = vy = 0.0
            if np.hypot(vx, vy) > 0.1:
                self._heading[j] = np.arctan2(vy, vx)
            self.pos[j] = (x, y)
            self.vel[j] = (vx, vy)
            self.active[j] = True
        self.vel[~self.active] = 0.0
        self.heading = self._heading.copy()

    def observe(self):
        """People present at the current time: (ids ``(H,)``, states ``(H, 5)`` [x, y, yaw, v, omega])."""
        a = self.active
        st = np.column_stack([self.pos[a], self._heading[a], np.linalg.norm(self.vel[a], axis=1), np.zeros(a.sum())])
        return self.ids[a].copy(), st.reshape(-1, 5)


def read_pedestrian_csv(path: str | Path, counts: dict | None = None) -> dict[int, np.ndarray]:
    """Parse the CSV into ``{id: (T, 3) [t, x, y]}`` sorted by t (T >= 1); raise ``ReplayFileError`` on a
    file that can not be read as t,id,x,y. Samples of one person at the same t are averaged; ``counts``
    (if given) receives {"duplicate_time", "single_sample", "gaps"}."""
    path = Path(path)
    if not path.is_file():
        raise ReplayFileError(f"{path}: no such file")
    per_id: dict[int, list[tuple[float, float, float]]] = {}
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise ReplayFileError(f"{path}: the file is empty; expected the header 't,id,x,y'") from None
        if [h.strip().lower() for h in header] != ["t", "id", "x", "y"]:
            raise ReplayFileError(f"{path}:1: header must be exactly 't,id,x,y', got {','.join(header)!r}")
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 4:
                raise ReplayFileError(f"{path}:{lineno}: expected 4 columns t,id,x,y, got {len(row)}")
            try:
                t, x, y = float(row[0]), float(row[2]), float(row[3])
                pid_f = float(row[1])
            except ValueError:
                raise ReplayFileError(f"{path}:{lineno}: non-numeric value in {row!r}") from None
            if not np.isfinite([t, x, y, pid_f]).all():
                raise ReplayFileError(f"{path}:{lineno}: non-finite value in {row!r}")
            if pid_f != int(pid_f):
                raise ReplayFileError(f"{path}:{lineno}: id must be an integer, got {row[1]!r}")
            per_id.setdefault(int(pid_f), []).append((t, x, y))
    if not per_id:
        raise ReplayFileError(f"{path}: no data rows after the header")
    out, dup = {}, 0
    for pid, rows in per_id.items():
        arr = np.array(sorted(rows), dtype=float)
        ts, inv = np.unique(arr[:, 0], return_inverse=True)
        if len(ts) < len(arr):
            dup += len(arr) - len(ts)
            xy = np.zeros((len(ts), 2))
            np.add.at(xy, inv, arr[:, 1:])
            arr = np.column_stack([ts, xy / np.bincount(inv)[:, None]])
        out[pid] = arr
    if counts is not None:
        _, c = split_segments(out, _dt_rec(out))
        counts.update(c, duplicate_time=dup)
    return out


def tracks_window(tracks: dict[int, np.ndarray], t0: float, t1: float) -> dict[int, np.ndarray]:
    """The samples with t0 <= t <= t1, times shifted so that t0 -> 0 (people with no sample left out)."""
    out = {}
    for pid, tr in tracks.items():
        m = (tr[:, 0] >= t0) & (tr[:, 0] <= t1)
        if m.any():
            w = tr[m].copy()
            w[:, 0] -= t0
            out[pid] = w
    return out
