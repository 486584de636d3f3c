"""Frame sources of a real node: OpenCV cameras and LiDAR replay.

`CameraSource` opens a device index, a stream URL (rtsp://, http://) or a
video file with cv2.VideoCapture and stamps every frame at capture: the clock
is read right after `grab()` returns (before the slower `retrieve()` decode).
A failed grab counts a failure and, after `reopen_after` failures in a row,
reopens the capture (at most every `reopen_every_s`); `status` says "ok",
"stalled" or "failed" for the node's health.

`LidarReplaySource` replays recorded scans from an `.npz` with `t (S,)`,
`counts (S,)` and `points (sum(counts), 3)` in the sensor frame; points are
transformed to the world with the configured mount (R_wl, origin).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from edge_node.lidar.scan import LidarScan
from schemas.config.sensors import LidarConfig


class CameraSource:
    """One OpenCV camera (see module docstring)."""

    def __init__(self, source: int | str, camera_id: str = "", *, clock: Callable[[], float] = time.time,
                 reopen_after: int = 10, reopen_every_s: float = 2.0, stall_after_s: float = 1.0) -> None:
        import cv2

        self._cv2 = cv2
        self.source = int(source) if isinstance(source, str) and source.isdigit() else source
        self.camera_id = camera_id
        self.clock = clock
        self.reopen_after = reopen_after
        self.reopen_every_s = reopen_every_s
        self.stall_after_s = stall_after_s
        self.failures = 0
        self.frames = 0
        self._last_ok = clock()
        self._last_open = -1e18
        self.cap = None
        self._open()

    def _open(self) -> None:
        self._last_open = self.clock()
        if self.cap is not None:
            self.cap.release()
        self.cap = self._cv2.VideoCapture(self.source)

    @property
    def opened(self) -> bool:
        return self.cap is not None and self.cap.isOpened()

    def read(self) -> tuple[np.ndarray, float] | None:
        """-> (BGR image, capture stamp in s) or None when no frame is available."""
        if not self.opened or not self.cap.grab():
            self.failures += 1
            now = self.clock()
            if self.failures >= self.reopen_after and now - self._last_open >= self.reopen_every_s:
                self._open()
            return None
        stamp = self.clock()
        ok, frame = self.cap.retrieve()
        if not ok or frame is None:
            self.failures += 1
            return None
        self.failures = 0
        self.frames += 1
        self._last_ok = stamp
        return frame, stamp

    def status(self) -> str:
        if not self.opened:
            return "failed"
        return "stalled" if self.clock() - self._last_ok > self.stall_after_s else "ok"

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


class LidarReplaySource:
    """Recorded LiDAR scans (see module docstring)."""

    def __init__(self, path: str | Path, cfg: LidarConfig, angular_step_rad: float | None = None) -> None:
        path = Path(path)
        if not path.is_file():
            from sapcope.exit_codes import MissingResource

            raise MissingResource(f"LiDAR replay file {path} does not exist")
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

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def scan(self, i: int) -> LidarScan:
        a, b = self.offsets[i], self.offsets[i + 1]
        return LidarScan(self.points[a:b], np.full(b - a, -1), self.origin.copy(), float(self.t[i]), self.step)

    def latest(self, t: float) -> LidarScan | None:
        """The last scan stamped at or before t (None before the first)."""
        i = int(np.searchsorted(self.t, t, side="right")) - 1
        return self.scan(i) if i >= 0 else None
