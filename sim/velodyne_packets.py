"""Velodyne VLP-16 UDP data packets made from a point cloud, and a loopback emitter.

A VLP-16 data packet (1206 bytes, VLP-16 user manual, "Data Packet Format"):
12 data blocks of 100 bytes, each ``0xFFEE``, azimuth (uint16 LE, 0.01 deg,
clockwise seen from above, 0 at the sensor's forward +x), then 2 firing
sequences x 16 lasers of (distance uint16 LE in 2 mm, reflectivity uint8);
then a timestamp (uint32 LE, microseconds past the hour), the return mode
(0x37 strongest) and the product id (0x22 VLP-16). Laser l fires at elevation
EL[l]; a block's second firing lies half-way to the next block's azimuth.

`encode_scan` bins points of the sensor frame (x forward, y left, z up, as
velodyne-decoder returns them) into that grid: column = round(az / h_res),
laser = nearest elevation (within 1 deg), the nearest return per cell. The
emitter (`VelodyneEmitter`, `python -m sim.velodyne_packets`) renders a
node's simulated LiDAR of the hallway (and of still people, if given) and sends one revolution per
1 / rate_hz as UDP packets to a loopback port, paced like a spinning sensor.
"""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np

from schemas.config import load_site
from schemas.geometry import hallway_rects
from sim.detector_noise import SimFrame
from sim.lidar import SimLidar

EL_DEG = np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15], dtype=float)
BLOCKS, LASERS = 12, 16
_RANGE_UNIT = 0.002


def encode_scan(points: np.ndarray, h_res_deg: float, t_us_past_hour: int = 0,
                rev_us: float = 0.0) -> list[bytes]:
    """Sensor-frame points (N, 3) -> VLP-16 packets covering one revolution (list of 1206-byte packets),
    stamped t_us_past_hour + k rev_us / n_packets."""
    n_col = int(round(360.0 / h_res_deg))
    n_col += n_col % 2
    grid = np.zeros((n_col, LASERS))
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    r = np.linalg.norm(p, axis=1)
    ok = (r > 0.3) & (r < 130.0)
    p, r = p[ok], r[ok]
    az = np.degrees(-np.arctan2(p[:, 1], p[:, 0])) % 360.0  # clockwise from +x
    el = np.degrees(np.arcsin(p[:, 2] / r))
    laser = np.argmin(np.abs(el[:, None] - EL_DEG[None, :]), axis=1)
    near = np.abs(el - EL_DEG[laser]) < 1.0
    col = np.round(az / (360.0 / n_col)).astype(np.int64) % n_col
    order = np.argsort(-r)  # nearest written last: the nearest return per cell wins
    sel = order[near[order]]
    grid[col[sel], laser[sel]] = r[sel]
    dist = np.round(grid / _RANGE_UNIT).astype(np.int64).clip(0, 65535)
    packets = []
    cols_per_packet = 2 * BLOCKS
    n_packets = -(-n_col // cols_per_packet)
    for k, c0 in enumerate(range(0, n_col, cols_per_packet)):
        b = bytearray()
        for blk in range(BLOCKS):
            c = (c0 + 2 * blk) % n_col
            azimuth = int(round(c * 36000.0 / n_col)) % 36000
            b += b"\xff\xee" + struct.pack("<H", azimuth)
            for f in (0, 1):
                for laser_i in range(LASERS):
                    d = int(dist[(c + f) % n_col, laser_i])
                    b += struct.pack("<HB", d, 100 if d else 0)
        ts = int(t_us_past_hour + k * rev_us / n_packets) % 3_600_000_000
        b += struct.pack("<I", ts) + bytes([0x37, 0x22])
        packets.append(bytes(b))
    return packets


class VelodyneEmitter:
    """Sends a node's simulated LiDAR as VLP-16 packets to udp (host, port): the hallway, and the
    people of `frame` (a sim.detector_noise.SimFrame, standing still) if given."""

    def __init__(self, lidar_cfg, hallway, address: tuple[str, int], seed: int = 0, frame=None) -> None:
        self.cfg = lidar_cfg
        self.address = address
        self.sim = SimLidar(lidar_cfg, hallway_rects(hallway), np.random.default_rng(seed))
        self.frame = frame if frame is not None else SimFrame(np.zeros((0, 17, 3)), np.zeros(0, np.int64),
                                                              np.zeros(0), None, None)
        self.sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def sensor_points(self, t: float) -> np.ndarray:
        """One simulated scan in the sensor frame (N, 3)."""
        scan = self.sim.scan(self.frame, t)
        return (scan.points - self.cfg.origin()) @ self.cfg.R_wl()  # world -> sensor: R^T (p - o)

    def run(self, duration_s: float | None = None) -> None:
        period = 1.0 / self.cfg.rate_hz
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t_end = None if duration_s is None else time.monotonic() + duration_s
        try:
            while not self._stop.is_set() and (t_end is None or time.monotonic() < t_end):
                t0 = time.monotonic()
                now = time.time()
                us = int((now % 3600.0) * 1e6)
                pkts = encode_scan(self.sensor_points(now), self.cfg.h_res_deg, us, period * 1e6)
                dt = period / len(pkts)
                for i, pkt in enumerate(pkts):
                    sock.sendto(pkt, self.address)
                    self.sent += 1
                    wait = t0 + (i + 1) * dt - time.monotonic()
                    if wait > 0:
                        self._stop.wait(wait)
        finally:
            sock.close()

    def start(self) -> "VelodyneEmitter":
        self._thread = threading.Thread(target=self.run, name="velodyne emitter", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m sim.velodyne_packets",
                                 description="Send a node's simulated LiDAR as VLP-16 UDP packets.")
    ap.add_argument("--site", required=True)
    ap.add_argument("--node", required=True)
    ap.add_argument("--to", default="127.0.0.1:2368", help="HOST:PORT to send to")
    ap.add_argument("--duration", type=float, default=None)
    args = ap.parse_args(argv)
    site = load_site(args.site)
    node = site.node(args.node)
    if node.lidar is None:
        raise SystemExit(f"node {node.id} has no lidar")
    host, _, port = args.to.rpartition(":")
    VelodyneEmitter(node.lidar, site.hallway, (host, int(port))).run(args.duration)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
