"""LiDAR inputs of a real node: live Velodyne UDP packets and the .npz replay, with an age limit.

`VelodyneLiveSource` binds the configured UDP port (`lidar.live =
"udp/HOST:PORT"`) in a receive thread and decodes the packets with
velodyne-decoder (`StreamDecoder`, model `lidar.model`, bundled
calibration); a revolution is complete when the azimuth wraps. The scan's
stamp is host time at the arrival of its first packet (the sensor's own
stamp is microseconds past the hour of a clock we do not know is synced);
the points, in the sensor frame (x forward, y left, z up), are moved to the
world with the mount (p_w = R_wl p_s + origin).

`fresh(scan, t_ref, max_age_s)`: a scan is used for a camera frame stamped
t_ref only if t_ref - scan.stamp <= max_age_s (and it is not more than
max_age_s in the future); otherwise the frame goes on without LiDAR and
Health says why (`lidar: stale: 0.84 s old`).
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from edge_node.lidar.scan import LidarScan
from schemas.config.sensors import LidarConfig

log = logging.getLogger(__name__)

# socket receive buffer (bytes): 2 MiB, room for many revolutions' packets (1206 bytes each) while
# the decoding thread is busy, so a slow decode does not drop packets of a scan
_RCVBUF_BYTES = 1 << 21
# the receive timeout (s): how long close() may wait for the thread to see the stop flag
_RECV_TIMEOUT_S = 0.2
# largest datagram read (bytes): over a Velodyne data packet (1206), a longer one is counted bad
_MAX_DATAGRAM_BYTES = 2048
_JOIN_TIMEOUT_S = 1.0  # close() waits this long for the receive thread (s), a few receive timeouts


def fresh(scan: LidarScan | None, t_ref: float, max_age_s: float) -> tuple[LidarScan | None, str]:
    """(scan or None, health text): the scan only if |t_ref - stamp| is within the age limit."""
    if scan is None:
        return None, "no scan yet"
    age = t_ref - scan.stamp
    if age > max_age_s:
        return None, f"stale: {age:.2f} s old (max_age_s {max_age_s})"
    if age < -max_age_s:
        return None, f"stale: {-age:.2f} s in the future (clock?)"
    return scan, "ok"


class VelodyneLiveSource:
    """Live Velodyne packets on UDP -> the newest complete scan (see module docstring)."""

    def __init__(self, cfg: LidarConfig, *, clock: Callable[[], float] = time.time, start: bool = True) -> None:
        try:
            import velodyne_decoder as vd
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise ImportError("a live LiDAR needs velodyne-decoder: pip install 'sap-cope[lidar]'") from exc
        if cfg.live is None:
            raise ValueError("VelodyneLiveSource needs lidar.live = 'udp/HOST:PORT'")
        try:
            model = getattr(vd.Model, cfg.model)
        except AttributeError:
            raise ValueError(f"lidar.model = {cfg.model!r} is not a velodyne-decoder model; "
                             f"one of {sorted(vd.Model.__members__)}") from None
        self._vd = vd
        self._config = vd.Config(model=model, timestamp_first_packet=True)
        self.cfg = cfg
        self.clock = clock
        self.R_wl = cfg.R_wl()
        self.origin = cfg.origin()
        self.step = np.radians(cfg.h_res_deg)
        self.counters = {"packets": 0, "scans": 0, "bad_packets": 0}
        self._lock = threading.Lock()
        self._scan: LidarScan | None = None
        self._stop = threading.Event()
        host, port = cfg.live_address()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
        self.sock.bind((host, port))
        self.sock.settimeout(_RECV_TIMEOUT_S)
        self._thread = threading.Thread(target=self._run, name="velodyne rx", daemon=True)
        if start:
            self._thread.start()

    def _to_scan(self, stamp: float, cloud: np.ndarray) -> LidarScan:
        pts = np.asarray(cloud[:, :3], dtype=float)
        ok = np.isfinite(pts).all(axis=1)
        ring = np.asarray(cloud[ok, 6], dtype=np.int64)
        return LidarScan(pts[ok] @ self.R_wl.T + self.origin, ring, self.origin.copy(), stamp, self.step)

    def _run(self) -> None:
        decoder = self._vd.StreamDecoder(self._config)
        size = self._vd.PACKET_SIZE
        while not self._stop.is_set():
            try:
                data = self.sock.recv(_MAX_DATAGRAM_BYTES)
            except TimeoutError:
                continue
            except OSError:
                break
            if len(data) != size:
                self.counters["bad_packets"] += 1
                continue
            self.counters["packets"] += 1
            try:
                out = decoder.decode(self.clock(), data)
            except Exception:  # noqa: BLE001 - a malformed packet must not stop the receiver
                self.counters["bad_packets"] += 1
                continue
            if out is not None:
                stamps, cloud = out
                scan = self._to_scan(float(stamps.host), np.asarray(cloud))
                with self._lock:
                    self._scan = scan
                    self.counters["scans"] += 1

    def latest(self, t: float | None = None) -> LidarScan | None:
        """The newest complete scan (any age: pass it through `fresh`)."""
        with self._lock:
            return self._scan

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=_JOIN_TIMEOUT_S)
        self.sock.close()
