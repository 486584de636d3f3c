"""LiDAR replay of a real node (cameras: `edge_node.capture`; live LiDAR: `edge_node.lidar.live`).

`LidarReplaySource` replays recorded scans from an `.npz` with `t (S,)`,
`counts (S,)` and `points (sum(counts), 3)` in the sensor frame; points are
transformed to the world with the configured mount (R_wl, origin).

Recorded stamps are kept (`start=None`), or the recording is re-timed to
play from `start` on the node's clock (scan i at start + t_i - t_0), and with
`loop` replayed again after its last scan (period = span + median scan
interval), as a stand-in for a live sensor next to looped video files.
`latest(t)` is the last scan at or before t, whatever its age: the node passes
it through `edge_node.lidar.live.fresh`, which drops scans older than
`lidar.max_age_s` (the end of a non-looped replay shows as stale).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edge_node.lidar.scan import LidarScan
from schemas.config.sensors import LidarConfig


class LidarReplaySource:
    """Recorded LiDAR scans (see module docstring)."""

    def __init__(self, path: str | Path, cfg: LidarConfig, angular_step_rad: float | None = None, *,
                 start: float | None = None, loop: bool = False) -> None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"LiDAR replay file {path} does not exist")
        with np.load(path, allow_pickle=False) as f:
            missing = {"t", "counts", "points"} - set(f.files)
            if missing:
                raise ValueError(f"{path}: missing array(s) {sorted(missing)} (need t, counts, points)")
            self.t = np.asarray(f["t"], float)
            counts = np.asarray(f["counts"], np.int64)
            pts = np.asarray(f["points"], float)
        if self.t.ndim != 1 or counts.shape != self.t.shape or pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"{path}: need t (S,), counts (S,), points (N, 3); got {self.t.shape}, {counts.shape}, {pts.shape}")
        if counts.sum() != pts.shape[0] or np.any(counts < 0):
            raise ValueError(f"{path}: counts sum to {counts.sum()} but points has {pts.shape[0]} rows")
        if not np.all(np.isfinite(pts)) or not np.all(np.isfinite(self.t)):
            raise ValueError(f"{path}: t and points must be finite")
        self.offsets = np.concatenate([[0], np.cumsum(counts)])
        self.points = pts @ cfg.R_wl().T + cfg.origin()
        self.origin = cfg.origin()
        self.step = angular_step_rad if angular_step_rad is not None else np.radians(cfg.h_res_deg)
        self.start = start
        self.loop = loop
        dt = np.diff(self.t)
        self.span = float(self.t[-1] - self.t[0] + (np.median(dt) if dt.size else 0.1)) if len(self.t) else 0.0

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def scan(self, i: int, stamp: float | None = None) -> LidarScan:
        a, b = self.offsets[i], self.offsets[i + 1]
        return LidarScan(self.points[a:b], np.full(b - a, -1), self.origin.copy(),
                         float(self.t[i]) if stamp is None else stamp, self.step)

    def latest(self, t: float) -> LidarScan | None:
        """The last scan stamped at or before t (None before the first), on the replay's time base."""
        if self.start is None:
            i = int(np.searchsorted(self.t, t, side="right")) - 1
            return self.scan(i) if i >= 0 else None
        tau = t - self.start  # time into the replay
        if tau < 0 or not len(self.t):
            return None
        k = int(tau // self.span) if self.loop and self.span > 0 else 0
        i = int(np.searchsorted(self.t, self.t[0] + tau - k * self.span, side="right")) - 1
        return self.scan(i, self.start + k * self.span + float(self.t[i] - self.t[0])) if i >= 0 else None
