"""Actuator drivers of the bridge: the protocol (`base.Driver`) and the serial board.

The simulated bed plant (`bridge.driver = "sim"`) is the simulator's
(`sim.bed_driver`) and is plugged in from outside by the `sapcope bridge`
command; `python -m sim.board_sim` serves the serial protocol over a
pseudo-terminal for tests without hardware.
"""

from app_layer.drivers.base import Driver, DriverError, Feedback
from app_layer.drivers.serial_driver import SerialDriver

__all__ = ["Driver", "DriverError", "Feedback", "make_driver"]


def make_driver(bridge) -> Driver:
    """The hardware driver named by `bridge.driver` ("serial")."""
    if bridge.driver == "serial":
        return SerialDriver.open(bridge.serial_port, bridge.serial_baud)
    if bridge.driver == "sim":
        raise ValueError("bridge.driver = 'sim' is the simulator's bed plant: run the bridge through "
                         "`sapcope bridge`, which plugs in sim.bed_driver")
    raise ValueError(f"unknown bridge.driver {bridge.driver!r} (expected 'sim' or 'serial')")
