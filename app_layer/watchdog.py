"""Bridge modes, command watchdog and stop ramp.

Pure core: time is an argument (float seconds), no clock, no I/O.

Modes
-----
- ``idle``: no command to follow; the wheels are (ramped to) zero.
- ``running``: following the last accepted command's first input `u0`,
  through the absolute and rate limits.
- ``stopping``: the watchdog tripped (no valid command for `timeout_s`, or
  the command is past its `valid_until`) or a stop was requested: the wheel
  speeds ramp to zero at `stop_decel` (<= the wheel rate limit), steering is
  held. Once both wheels are at zero the mode becomes ``idle``. A new valid
  command resumes ``running`` without operator action.
- ``estop``: latched emergency stop (requested by an operator or reported by
  the actuator): wheels ramp to zero at the wheel rate limit (the fastest the
  limits allow), commands are ignored until `reset_estop()`.

Stop ramp (per wheel i, from the trip time t_0):

    v_i(t) = sign(v_i(t_0)) * max(|v_i(t_0)| - a (t - t_0), 0)

so the wheels are at zero after `stop_time(u, a) = max_i |v_i(t_0)| / a`, and
after the last valid command at the latest after

    timeout_s + max_i |v_i| / a   (+ one control period of discretisation).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Callable

import numpy as np

from app_layer.limits import InputLimits, apply_limits, check_input


class Mode(str, Enum):
    IDLE = "idle"
    RUNNING = "running"
    STOPPING = "stopping"
    ESTOP = "estop"


# Fault / trip reasons (strings reported in RobotState.faults).
TRIP_TIMEOUT = "watchdog_timeout"
TRIP_EXPIRED = "command_expired"
TRIP_REQUESTED = "stop_requested"
TRIP_ESTOP = "estop"


def stop_time(u: np.ndarray, decel: float) -> float:
    """Time for the stop ramp to bring both wheels of `u` (4,) to zero: max(|v_f|,|v_r|)/a."""
    if not decel > 0:
        raise ValueError(f"decel must be > 0, got {decel}")
    arr = check_input(u)
    return float(np.max(np.abs(arr[:2])) / decel)


@dataclass
class BridgeController:
    """Mode machine + watchdog + limits; `step(now)` returns the input to apply."""

    limits: InputLimits
    timeout_s: float
    stop_decel: float
    mode: Mode = Mode.IDLE
    u: np.ndarray = field(default_factory=lambda: np.zeros(4))
    trip_reason: str = ""
    _target: np.ndarray | None = None
    _cmd_t: float = float("-inf")
    _valid_until_t: float = float("-inf")
    _last_t: float | None = None

    def __post_init__(self) -> None:
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
        wheel_rate = float(np.min(self.limits.rate_limit[:2]))
        if not 0 < self.stop_decel <= wheel_rate + 1e-12:
            raise ValueError(
                f"stop_decel={self.stop_decel} must be in (0, {wheel_rate}] (the wheel rate limit)"
            )
        self.u = check_input(self.u).copy()

    @classmethod
    def from_config(cls, bridge) -> "BridgeController":
        return cls(
            limits=InputLimits.from_config(bridge),
            timeout_s=bridge.watchdog_timeout_s,
            stop_decel=bridge.stop_decel_mps2,
        )

    # -- events ---------------------------------------------------------------
    def command(self, u0: np.ndarray, valid_until_t: float, now: float) -> bool:
        """Follow a command the gate accepted. Returns False (ignored) in e-stop."""
        target = check_input(u0, "u0")
        if self.mode is Mode.ESTOP:
            return False
        self._target = target.copy()
        self._cmd_t = float(now)
        self._valid_until_t = float(valid_until_t)
        self.mode = Mode.RUNNING
        self.trip_reason = ""
        return True

    def request_stop(self, now: float) -> None:
        """Controlled stop (e.g. SIGTERM): ramp down like a watchdog trip."""
        if self.mode is not Mode.ESTOP:
            self._trip(TRIP_REQUESTED)

    def estop(self) -> None:
        """Latch the emergency stop."""
        self.mode = Mode.ESTOP
        self.trip_reason = TRIP_ESTOP
        self._target = None

    def reset_estop(self) -> None:
        """Leave e-stop; the bed stays idle until the next valid command."""
        if self.mode is Mode.ESTOP:
            self.mode = Mode.STOPPING if np.any(self.u[:2] != 0) else Mode.IDLE
            self.trip_reason = ""

    def _trip(self, reason: str) -> None:
        self.mode = Mode.STOPPING
        self.trip_reason = reason
        self._target = None

    # -- control tick -----------------------------------------------------------
    @property
    def target(self) -> np.ndarray | None:
        """The input being followed (the last accepted command's u0), None when not running."""
        return None if self._target is None else self._target.copy()

    def step(self, now: float, shape: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
        """Advance to time `now` and return the input to apply, shape (4,).

        `shape` (e.g. the separation monitor's `limit`) maps the followed target
        (4,) -> (4,) before the absolute and rate limits, so a cap that falls is
        followed within the rate limits, never as a step.
        """
        dt = 0.0 if self._last_t is None else max(0.0, float(now) - self._last_t)
        self._last_t = float(now)
        if self.mode is Mode.RUNNING:
            if now > self._valid_until_t:
                self._trip(TRIP_EXPIRED)
            elif now - self._cmd_t > self.timeout_s:
                self._trip(TRIP_TIMEOUT)
        if self.mode is Mode.RUNNING and self._target is not None:
            target = self._target if shape is None else check_input(shape(self._target.copy()), "shaped target")
            self.u, _ = apply_limits(target, self.u, dt, self.limits)
        else:
            # stopping / estop / idle: v_i <- sign(v_i) max(|v_i| - a dt, 0), steering held
            decel = (
                float(np.min(self.limits.rate_limit[:2]))
                if self.mode is Mode.ESTOP
                else self.stop_decel
            )
            u = self.u.copy()
            u[:2] = np.sign(u[:2]) * np.maximum(np.abs(u[:2]) - decel * dt, 0.0)
            self.u = np.clip(u, -self.limits.abs_limit, self.limits.abs_limit)
            if self.mode is Mode.STOPPING and not np.any(self.u[:2]):
                self.mode = Mode.IDLE
        return self.u.copy()

    def time_to_stop(self) -> float:
        """Ramp time from the current input to standstill at `stop_decel`."""
        return stop_time(self.u, self.stop_decel)
