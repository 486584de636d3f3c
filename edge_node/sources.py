"""Where an edge node's frames come from: the frame-source interface and the real sources.

The node loop (`edge_node.node`) asks its `FrameSource` for the next `FrameSet`
once per grid instant and runs the pipeline on it; it knows nothing else about
the sensors. The real sources live here:

- `CameraLidarSource`: one grab thread per camera (`edge_node.capture`), the
  YOLO-pose detector of `perception.detector`, and the LiDAR (live Velodyne
  UDP, `edge_node.lidar.live`, or a looped `.npz` replay, `LidarReplaySource`);
- `LidarReplaySource`: recorded scans, also used by `sapcope config check`.

The simulated source (cameras and LiDAR rendered from the bus's WorldTruth)
lives in `sim.edge_source` and is plugged in from outside by the `sapcope edge`
command when the site says `perception.detector.backend = "sim"`; no module of
the edge node imports the simulator.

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

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from edge_node.capture import CameraCapture
from edge_node.detectors import Detections2D, make_detector
from edge_node.lidar.live import VelodyneLiveSource, fresh
from edge_node.lidar.scan import LidarScan
from schemas.config.sensors import LidarConfig, NodeConfig
from schemas.config.site import SiteConfig
from schemas.errors import ConfigError

NS_PER_S = 1e9  # capture stamps travel in integer ns of the site clock
HEALTH_TEXT_MAX = 200  # characters of a camera's failure text kept in Health detail


@dataclass(frozen=True)
class FrameSet:
    """One instant of a node's sensors: what the pipeline takes.

    detections: one entry per camera of the node, in config order (None: no new frame
    from that camera, or it failed); scan: the LiDAR scan to pair with them, or None;
    capture_ns: the capture stamp of the oldest camera frame used (ns, site clock).
    """

    detections: list[Detections2D | None]
    scan: LidarScan | None
    capture_ns: int


@runtime_checkable
class FrameSource(Protocol):
    """The node's sensors as the loop sees them.

    `status` is the Health detail the source keeps up to date (one entry per camera id:
    "starting", "ok", "stalled" or "failed: ..."; "lidar" when it has one), `counters`
    its Health counters (merged into the node's).
    """

    status: dict[str, str]
    counters: dict[str, int]

    def start(self, bus: Any) -> None:
        """Called once the node has joined the bus (a source that reads the bus subscribes here)."""

    def next(self) -> FrameSet | None:
        """The newest frame set, or None when nothing new arrived since the last call (stalled)."""

    def close(self) -> None:
        """Release the sensors (idempotent)."""


# (site, node, seed) -> the node's source; the seed is the simulated sensors' noise seed
SourceFactory = Callable[[SiteConfig, NodeConfig, int], FrameSource]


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


class CameraLidarSource:
    """Cameras (one grab thread each, `edge_node.capture`) + LiDAR (live Velodyne or replay) -> one frame set.

    Each `next()` takes every camera's newest frame (a camera without a new one is
    skipped for this frame: 'stale' counted; without any for `fail_after_s`
    it is 'failed' and reopened with backoff by its thread, the others go on),
    detects, and pairs the newest LiDAR scan if it is within `lidar.max_age_s`
    of the newest camera stamp (else none, Health `lidar: stale ...`).
    A missing model or a busy LiDAR port raises ConfigError at construction,
    before the node compiles its kernels or joins the bus.
    """

    def __init__(self, site: SiteConfig, node: NodeConfig) -> None:
        self.status: dict[str, str] = {c.id: "starting" for c in node.cameras}
        self.counters: dict[str, int] = {}
        self.cams: list[CameraCapture] = []
        for c in node.cameras:
            if c.source is None:
                raise ConfigError(f"camera {c.id}: real mode needs nodes.cameras.source (device index, URL or file)")
        detector = site.perception.detector
        try:  # a missing or unloadable model is a one-line error naming the key, not a traceback
            self.detectors = [make_detector(detector, c) for c in node.cameras]
        except (OSError, ValueError, RuntimeError, ImportError) as exc:
            raise ConfigError(f"perception.detector ({detector.backend}, model_path = "
                              f"{detector.model_path}): {exc}") from None
        self.lidar_cfg = node.lidar
        self.lidar = _open_lidar(node)
        for c in node.cameras:  # last: nothing to stop if the above failed
            self.cams.append(CameraCapture(c.source, c.id, site.perception.capture))
        if self.lidar is not None:
            self.status["lidar"] = "starting"

    def start(self, bus: Any) -> None:
        """The cameras' grab threads run from construction on; nothing to do on the bus."""

    def next(self) -> FrameSet | None:
        dets, stamps = [], []
        for cam, det in zip(self.cams, self.detectors):
            frame = cam.take()
            for k, v in cam.counters.items():
                self.counters[f"{cam.camera_id}.{k}"] = v
            if frame is None:
                dets.append(None)
                self.status[cam.camera_id] = cam.health()
                continue
            try:
                dets.append(det.detect(frame.image, frame.stamp))
                stamps.append(frame.stamp)
                self.status[cam.camera_id] = "ok"
            except Exception as exc:  # noqa: BLE001 - one camera failing must not stop the node
                dets.append(None)
                self.status[cam.camera_id] = f"failed: {type(exc).__name__}: {exc}"[:HEALTH_TEXT_MAX]
        if not stamps:
            return None
        return FrameSet(dets, self._scan(max(stamps)), int(min(stamps) * NS_PER_S))

    def _scan(self, t_newest: float) -> LidarScan | None:
        """The newest LiDAR scan if it is fresh against the newest camera stamp (s), else None."""
        if self.lidar is None:
            return None
        scan, why = fresh(self.lidar.latest(t_newest), t_newest, self.lidar_cfg.max_age_s)
        self.status["lidar"] = why
        self.counters["lidar.stale"] = self.counters.get("lidar.stale", 0) + (scan is None)
        for k, v in getattr(self.lidar, "counters", {}).items():
            self.counters[f"lidar.{k}"] = v
        return scan

    def close(self) -> None:
        for cam in self.cams:
            cam.close()
        if hasattr(self.lidar, "close"):
            self.lidar.close()


def _open_lidar(node: NodeConfig) -> VelodyneLiveSource | LidarReplaySource | None:
    """The node's LiDAR: live Velodyne UDP, a looped replay re-timed to now, or None."""
    lidar = node.lidar
    try:
        if lidar is not None and lidar.live is not None:
            return VelodyneLiveSource(lidar)
        if lidar is not None and lidar.replay is not None:
            return LidarReplaySource(lidar.replay, lidar, start=time.time(), loop=True)
    except (OSError, ValueError, ImportError) as exc:
        key = "live" if lidar.live is not None else "replay"
        raise ConfigError(f"nodes {node.id}: lidar.{key} = {getattr(lidar, key)}: {exc}") from None
    return None


def real_source(site: SiteConfig, node: NodeConfig, seed: int) -> CameraLidarSource:
    """The `SourceFactory` of a real node (the seed is unused: no simulated noise)."""
    return CameraLidarSource(site, node)
