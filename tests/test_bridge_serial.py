"""Serial driver against a pseudo-terminal with a fake actuator board speaking the protocol."""

from __future__ import annotations

import os
import select
import threading
import time

import numpy as np
import pytest
import serial  # noqa: F401  (pyserial, from the test extra: a missing install must fail, not skip)

from app_layer.drivers import serial_driver as sd
from app_layer.drivers.base import Driver


class FakeBoard(threading.Thread):
    """Actuator firmware stand-in on the pty master: answers each SP with an ST."""

    def __init__(self, fd: int, corrupt_every: int = 0) -> None:
        super().__init__(daemon=True)
        self.fd = fd
        self.corrupt_every = corrupt_every
        self.stop_event = threading.Event()
        self.setpoints: list[np.ndarray] = []
        self.estop = False
        self.bad_frames = 0
        self.splitter = sd.LineSplitter()
        self.pose = np.zeros(3)

    def run(self) -> None:
        sent = 0
        while not self.stop_event.is_set():
            ready, _, _ = select.select([self.fd], [], [], 0.02)
            if not ready:
                continue
            try:
                data = os.read(self.fd, 4096)
            except OSError:
                return
            for line in self.splitter.feed(data):
                try:
                    kind, fields = sd.decode_frame(line)
                except sd.FrameError:
                    self.bad_frames += 1
                    continue
                seq = int(fields[0])
                if kind == sd.ESTOP:
                    self.estop = True
                elif kind == sd.ESTOP_RESET:
                    self.estop = False
                elif kind == sd.SETPOINT:
                    u = sd.parse_floats(fields[1:])
                    self.setpoints.append(u)
                    applied = np.zeros(4) if self.estop else u
                    self.pose[0] += 0.02 * applied[0]
                    flags = sd.FLAG_ESTOP if self.estop else 0
                    frame = sd.state_frame(seq, applied, self.pose, [applied[0], 0.0, 0.0], flags)
                    sent += 1
                    if self.corrupt_every and sent % self.corrupt_every == 0:
                        frame = frame.replace(b"ST,", b"ST,9", 1)  # checksum no longer matches
                    os.write(self.fd, b"noise" + frame)


@pytest.fixture()
def board_and_driver():
    master, slave = os.openpty()
    board = FakeBoard(master, corrupt_every=5)
    board.start()
    driver = sd.SerialDriver.open(os.ttyname(slave), 115200)
    yield board, driver
    driver.close()
    board.stop_event.set()
    board.join(timeout=2)
    os.close(master)
    os.close(slave)


def wait_for(pred, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return False


def test_frame_round_trip_and_checksum():
    frame = sd.setpoint_frame(7, np.array([0.5, -0.25, 0.1, -0.1]))
    kind, fields = sd.decode_frame(frame)
    assert kind == "SP" and fields[0] == "7"
    assert np.allclose(sd.parse_floats(fields[1:]), [0.5, -0.25, 0.1, -0.1])
    tampered = frame.replace(b"0.5000", b"0.6000")
    with pytest.raises(sd.FrameError, match="checksum"):
        sd.decode_frame(tampered)
    with pytest.raises(sd.FrameError):
        sd.decode_frame(b"$SP,1,2*00\r\n")
    body = b"SP,1,nan,0,0,0"
    with pytest.raises(sd.FrameError, match="non-finite"):
        sd.parse_floats(sd.decode_frame(b"$" + body + b"*%02X\r\n" % sd.checksum(body))[1][1:])


def test_line_splitter_resyncs_after_garbage():
    sp = sd.LineSplitter()
    frame = sd.setpoint_frame(1, np.zeros(4))
    lines = sp.feed(b"\x00\xff" * 200 + frame[:10])
    lines += sp.feed(frame[10:] + b"junk\n" + frame)
    assert lines.count(frame) == 2


def test_serial_driver_setpoints_feedback_and_bad_frames(board_and_driver):
    board, driver = board_and_driver
    assert isinstance(driver, Driver)
    targets = [np.array([0.1 * k, 0.1 * k, 0.01 * k, -0.01 * k]) for k in range(1, 8)]
    for u in targets:
        driver.apply(u, 0.02)
        assert wait_for(lambda: len(board.setpoints) >= 1 and np.allclose(board.setpoints[-1], u, atol=1e-4))
    assert wait_for(lambda: driver.poll() is not None and driver.ack_seq == driver.seq)
    fb = driver.poll()
    assert np.allclose(fb.wheel_speed, targets[-1][:2], atol=1e-4)
    assert np.allclose(fb.steering, targets[-1][2:], atol=1e-4)
    assert fb.pose[0] > 0 and not fb.estop
    # every 5th ST frame was corrupted by the board: counted, not applied, link keeps going
    assert driver.frames_bad >= 1 and driver.frames_ok >= 5
    assert board.bad_frames == 0


def test_serial_driver_estop_round_trip(board_and_driver):
    board, driver = board_and_driver
    driver.apply(np.array([0.4, 0.4, 0, 0]), 0.02)
    driver.estop()
    assert wait_for(lambda: board.estop)
    driver.apply(np.array([0.4, 0.4, 0, 0]), 0.02)
    assert wait_for(lambda: driver.poll().estop)
    fb = driver.poll()
    assert "actuator_estop" in fb.faults and np.all(fb.wheel_speed == 0)
    driver.reset_estop()
    assert wait_for(lambda: not board.estop)


def test_open_missing_port_raises_driver_error():
    from app_layer.drivers.base import DriverError

    with pytest.raises(DriverError, match="cannot open"):
        sd.SerialDriver.open("/dev/does-not-exist-sapcope", 115200)


def test_serial_driver_drives_the_simulated_board_and_its_watchdog():
    from sim.board_sim import BOARD_WATCHDOG_S, open_board
    from schemas.config.planning import RobotConfig
    from sim.bed_plant import BedPlant

    board, path, master, slave = open_board(BedPlant(RobotConfig(), seed=0, pose=(1.5, 0.0, 0.0)))
    driver = sd.SerialDriver.open(path, 115200)
    try:
        for _ in range(40):  # 0.8 s at 50 Hz
            fb = driver.apply(np.array([0.4, 0.4, 0.0, 0.0]), 0.02)
            time.sleep(0.02)
        assert fb.pose[0] > 1.5 + 0.1 and fb.wheel_speed[0] > 0.3
        assert fb.velocity[0] > 0.3 and not fb.faults
        time.sleep(BOARD_WATCHDOG_S + 0.2)  # host goes silent: the board brakes by itself
        driver.apply(np.array([0.0, 0.0, 0.0, 0.0]), 0.02)
        assert wait_for(lambda: "actuator_watchdog" in driver.poll().faults)
        assert driver.poll().wheel_speed[0] < 0.05  # it had braked to zero on its own
    finally:
        driver.close()
        board.stop_event.set()
        board.join(2)
        os.close(master)
        os.close(slave)
