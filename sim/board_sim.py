"""A simulated actuator board speaking the serial protocol of `serial_driver`.

It runs the bed plant (`sim.bed_plant.BedPlant`) behind a pseudo-terminal,
so the bridge's serial path can be exercised end to end without hardware:

    python -m sim.board_sim            # prints the pty path, e.g. /dev/pts/7
    sapcope bridge --site deploy/site.toml --set bridge.driver=serial --set bridge.serial_port=/dev/pts/7

Behaviour of the firmware it imitates (see the protocol in `serial_driver`):
each SP frame sets the target and is answered by an ST frame; the plant is
integrated over the wall time between frames; ES latches the e-stop (target
forced to zero, flag bit 0), ER releases it; no valid SP for 0.5 s brakes to
zero (flag bit 1, reported in the next ST); frames with a bad checksum are counted and reported once
in the next ST (flag bit 4).
"""

from __future__ import annotations

import argparse
import os
import select
import signal
import threading
import time
import tty

import numpy as np

from app_layer.drivers import serial_driver as sd
from schemas.config.planning import RobotConfig
from schemas.config.site import load_site
from sim.bed_plant import BedPlant

BOARD_WATCHDOG_S = 0.5


class BoardSim(threading.Thread):
    """Serve the protocol on file descriptor `fd` (a pty master) with `plant` (a BedPlant)."""

    def __init__(self, fd: int, plant, *, clock=time.monotonic) -> None:
        super().__init__(daemon=True, name="board-sim")
        self.fd = fd
        self.plant = plant
        self.clock = clock
        self.stop_event = threading.Event()
        self.splitter = sd.LineSplitter()
        self.target = np.zeros(4)
        self.estop = False
        self.bad_frames = 0
        self.setpoints = 0
        self._bad_since_report = 0
        self._last_sp = None
        self._last_step = None
        self._watchdog_tripped = False

    def _advance(self, now: float) -> None:
        if self._last_step is not None and now > self._last_step:
            self.plant.step(self.target if not self.estop else np.zeros(4), now - self._last_step)
        self._last_step = now

    def _flags(self, now: float) -> int:
        flags = sd.FLAG_ESTOP if self.estop else 0
        if self._watchdog_tripped:  # reported once, in the first ST after the trip
            flags |= sd.FLAG_BOARD_WATCHDOG
            self._watchdog_tripped = False
        if self._bad_since_report:
            flags |= sd.FLAG_CHECKSUM
            self._bad_since_report = 0
        return flags

    def handle(self, line: bytes, now: float) -> bytes | None:
        """Process one received line; returns the reply frame (or None)."""
        try:
            kind, fields = sd.decode_frame(line)
            seq = int(fields[0])
            values = sd.parse_floats(fields[1:]) if kind == sd.SETPOINT else None
        except (sd.FrameError, ValueError):
            self.bad_frames += 1
            self._bad_since_report += 1
            return None
        self._advance(now)
        if kind == sd.ESTOP:
            self.estop = True
        elif kind == sd.ESTOP_RESET:
            self.estop = False
        elif kind == sd.SETPOINT:
            self.target = values
            self._last_sp = now
            self.setpoints += 1
            st = self.plant.state()
            u = np.concatenate([st.wheel_speed, st.steering])
            return sd.state_frame(seq, u, st.pose, st.velocity, self._flags(now))
        return None

    def run(self) -> None:
        while not self.stop_event.is_set():
            ready, _, _ = select.select([self.fd], [], [], 0.05)
            now = self.clock()
            if self._last_sp is not None and now - self._last_sp > BOARD_WATCHDOG_S and self.target.any():
                self.target = np.zeros(4)  # board watchdog: brake on its own
                self._watchdog_tripped = True
            if not ready:
                self._advance(now)
                continue
            try:
                data = os.read(self.fd, 4096)
            except OSError:
                return
            for line in self.splitter.feed(data):
                reply = self.handle(line, now)
                if reply is not None:
                    try:
                        os.write(self.fd, reply)
                    except OSError:
                        return


def open_board(plant) -> tuple[BoardSim, str, int, int]:
    """Start a BoardSim on a new pty; returns (board, slave path, master fd, slave fd)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    board = BoardSim(master, plant)
    board.start()
    return board, os.ttyname(slave), master, slave


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.board_sim",
                                description="Simulated bed actuator board on a pseudo-terminal (serial protocol v1).")
    p.add_argument("--site", default=None, help="site TOML for the robot geometry (default: paper values)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pose", default="1.5,0,0", help="start pose X,Y,PSI")
    args = p.parse_args(argv)
    robot = RobotConfig()
    if args.site:
        robot = load_site(args.site).robot
    pose = [float(v) for v in args.pose.split(",")]
    board, path, master, slave = open_board(BedPlant(robot, seed=args.seed, pose=pose))
    print(path, flush=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    board.stop_event.set()
    board.join(2)
    os.close(master)
    os.close(slave)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
