"""Settings of the bridge's speed-and-separation monitor (`[bridge.separation]`).

The monitor (`app_layer.separation.SeparationMonitor`) caps the commanded wheel
speed from the distance and closing speed of the nearest tracked person, using
the central layer's `Tracks` directly, independent of the planner. Its
parameters are its own (not the planner's), so a planner misconfiguration can
not loosen it. SI units: m, s, m/s, m/s^2.
"""

from __future__ import annotations

from pydantic import Field, model_validator

from schemas.config.base import Section


class SeparationConfig(Section):
    """Speed-and-separation monitor of the bed bridge."""

    enabled: bool = Field(True, description="Cap the wheel speed by the nearest person's distance and closing speed.")
    person_radius_m: float = Field(
        0.3, gt=0, le=1.5,
        description="Radius of the disc of a tracked person (body + the track's position error) [m].",
    )
    reaction_time_s: float = Field(
        0.3, ge=0, le=2.0,
        description="Bridge + actuator latency before braking starts (tracks age is extrapolated separately) [s].",
    )
    decel_mps2: float = Field(
        0.8, gt=0, le=10.0,
        description="Braking deceleration assumed (<= bridge.stop_decel_mps2, which the bridge checks) [m/s^2].",
    )
    margin_m: float = Field(
        0.15, ge=0, le=3.0, description="Border-to-border distance kept to every person once the bed stands [m]."
    )
    creep_mps: float = Field(
        0.15, ge=0, le=1.0, description="Wheel-speed cap while the tracks are stale [m/s]."
    )
    uncertainty_sigmas: float = Field(
        2.0, ge=0, le=5.0,
        description="A track's disc is widened by this many standard deviations of its position [-].",
    )
    max_uncertainty_m: float = Field(
        0.5, ge=0, le=3.0, description="Upper bound of that widening (a coasting track's grows without bound) [m]."
    )
    stale_after_s: float = Field(
        0.5, gt=0, le=10.0, description="Tracks older than this: the cap falls to creep_mps [s]."
    )
    dead_after_s: float = Field(
        1.5, gt=0, le=30.0, description="Tracks older than this, or none received yet: the cap is 0 [s]."
    )

    data_latency_s: float = Field(
        0.5, ge=0, le=10.0,
        description="Allowed age of the sensor data the tracks rest on (Tracks.header.capture_ns) beyond which "
        "it counts towards staleness [s].",
    )

    @model_validator(mode="after")
    def _consistent(self) -> "SeparationConfig":
        if self.dead_after_s <= self.stale_after_s:
            raise ValueError(
                f"bridge.separation.dead_after_s={self.dead_after_s} must exceed "
                f"bridge.separation.stale_after_s={self.stale_after_s}"
            )
        return self
