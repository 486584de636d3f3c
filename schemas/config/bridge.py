"""Settings of the bed actuator bridge (the `[bridge]` section).

The bridge is the last safety layer between the central layer's plans and the
bed's actuators, so it carries its own limits (they may be tighter than the
planner's, never looser: `sapcope bridge` refuses to start otherwise).

Inputs are ordered `u = [v_f, v_r, d_f, d_r]` (wheel speeds in m/s, steering
angles in rad); rate limits are per second (the paper's `[1, 1, pi/24, pi/24]`
read as m/s^2 and rad/s).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from schemas.config.base import Section
from schemas.config.separation import SeparationConfig

_PAPER_ABS = (0.7, 0.7, math.pi / 2, math.pi / 2)
_PAPER_RATE = (1.0, 1.0, math.pi / 24, math.pi / 24)


class BridgeConfig(Section):
    """Command gate, limits, watchdog and actuator driver of one bed."""

    robot_id: str = Field("bed1", min_length=1, description="Robot this bridge drives.")
    allowed_sources: tuple[str, ...] = Field(
        ("cl",),
        min_length=1,
        description="Header source ids whose PlanCommands are obeyed: the central layer's "
        "Bus source (`sapcope central` publishes as process 'central', source 'cl').",
    )
    command_public_key: Path | None = Field(
        None,
        description="Ed25519 public key (PEM) of the central layer: only commands signed with its private key "
        "(central.command_key) are obeyed. Unset: commands are not authenticated (a warning at start; any "
        "session that can publish on the command key can command the bed within the limits).",
    )
    watchdog_timeout_s: float = Field(
        0.3, gt=0, le=5.0, description="No valid command for this long: ramp to a stop."
    )
    max_command_age_s: float = Field(
        0.5,
        gt=0,
        le=5.0,
        description="A command whose plan stamp is older than this on arrival is stale.",
    )
    max_clock_skew_s: float = Field(
        0.2,
        ge=0,
        le=5.0,
        description="A command stamped further than this in the future is rejected.",
    )
    stop_decel_mps2: float = Field(
        1.0, gt=0, description="Wheel-speed ramp when stopping (<= the wheel rate limit)."
    )
    abs_limit: tuple[float, float, float, float] = Field(
        _PAPER_ABS, description="|u_i| <= abs_limit_i for [v_f, v_r, d_f, d_r] (m/s, rad)."
    )
    rate_limit: tuple[float, float, float, float] = Field(
        _PAPER_RATE, description="|du_i/dt| <= rate_limit_i (m/s^2, rad/s)."
    )
    control_rate_hz: float = Field(
        50.0, gt=0, le=1000, description="Rate at which setpoints are sent to the driver."
    )
    state_rate_hz: float = Field(20.0, gt=0, le=200, description="Rate of RobotState messages.")
    driver: Literal["sim", "serial"] = Field("sim", description="Actuator driver backend.")
    serial_port: str = Field("/dev/ttyUSB0", description="Serial device of the actuator board.")
    serial_baud: int = Field(115200, gt=0, description="Serial baud rate.")
    plant_seed: int = Field(0, ge=0, description="Seed of the simulated plant's noise.")
    separation: SeparationConfig = SeparationConfig()

    @model_validator(mode="after")
    def _consistent(self) -> "BridgeConfig":
        for name in ("abs_limit", "rate_limit"):
            values = getattr(self, name)
            if not all(math.isfinite(v) and v > 0 for v in values):
                raise ValueError(f"bridge.{name} must be 4 finite positive numbers, got {values}")
        if self.stop_decel_mps2 > min(self.rate_limit[0], self.rate_limit[1]) + 1e-12:
            raise ValueError(
                f"bridge.stop_decel_mps2={self.stop_decel_mps2} exceeds the wheel rate limit "
                f"{min(self.rate_limit[:2])} m/s^2; lower it or raise bridge.rate_limit"
            )
        if self.separation.decel_mps2 > self.stop_decel_mps2 + 1e-12:
            raise ValueError(
                f"bridge.separation.decel_mps2={self.separation.decel_mps2} exceeds "
                f"bridge.stop_decel_mps2={self.stop_decel_mps2}: the monitor may not assume harder braking than the stop ramp"
            )
        if self.state_rate_hz > self.control_rate_hz:
            raise ValueError(
                f"bridge.state_rate_hz={self.state_rate_hz} must not exceed "
                f"bridge.control_rate_hz={self.control_rate_hz}"
            )
        return self
