"""The actuator driver protocol.

A driver takes one setpoint per control tick and returns the latest measured
state. Drivers never raise on a single bad frame; they report faults in
`Feedback.faults`. A driver that cannot talk to its hardware at all raises
`DriverError` (an OSError) from `open`/`apply`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from schemas.shell.exit_codes import DeviceError


class DriverError(DeviceError):
    """The actuator cannot be reached or refused the link."""


@dataclass
class Feedback:
    """Measured state of the bed.

    pose (3,) [X, Y, psi] world frame (odometry or plant truth),
    velocity (3,) [vx, vy, psi_dot], wheel_speed (2,) [v_f, v_r] m/s,
    steering (2,) [d_f, d_r] rad, estop: the actuator reports an active
    e-stop (hardware button or its own watchdog), faults: short strings.
    """

    pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wheel_speed: np.ndarray = field(default_factory=lambda: np.zeros(2))
    steering: np.ndarray = field(default_factory=lambda: np.zeros(2))
    estop: bool = False
    faults: list[str] = field(default_factory=list)


@runtime_checkable
class Driver(Protocol):
    def apply(self, u: np.ndarray, dt: float) -> Feedback:
        """Send setpoint `u` (4,) [v_f, v_r, d_f, d_r], valid for the next `dt` s; return feedback."""

    def estop(self) -> None:
        """Command the actuator into its emergency stop (latched)."""

    def reset_estop(self) -> None:
        """Release the actuator's emergency stop (operator action)."""

    def close(self) -> None:
        """Release the hardware (idempotent)."""
