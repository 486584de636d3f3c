"""The central layer's braking-safe command filter (`[safety]`, see
``central_layer.planning.safety``): passive safety, not in the paper.

Whatever the planner returns, the command that goes out must leave the bed able
to stop, inside its rate limits, before its footprint reaches any tracked
person's predicted disc (constant velocity and turn rate, the track's position
uncertainty, a growth for people who do not keep their velocity, a margin).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from schemas.config.base import Section


class SafetyConfig(Section):
    """Braking-safe filter after the planner and/or a braking-distance term in the MPC's clearance."""

    enabled: bool = Field(True, description="Check (and if needed slow down) every command before it goes out.")
    mode: Literal["filter", "constraint", "both"] = Field(
        "filter",
        description="'filter': the braking check after the planner (central_layer/planning/safety.py); "
        "'constraint': no check, the MPC's human clearance grows by the current stopping distance "
        "v (T_s + reaction) + v^2 / (2 a) instead; 'both'.",
    )
    reaction_time_s: float = Field(
        0.1, ge=0, le=2.0,
        description="Latency from the command to the start of braking beyond the planner period (bridge, "
        "actuators) [s]: the command is assumed held for T_s + this before the next one can brake.",
    )
    decel_mps2: float = Field(
        1.0, gt=0, le=10.0,
        description="Braking deceleration of the wheel speeds [m/s^2]; the robot's wheel rate bound caps it "
        "(robot.rate_bounds[0] per second).",
    )
    margin_m: float = Field(0.10, ge=0, le=2.0, description="Border-to-border distance kept to a person's disc [m].")
    sigma_k: float = Field(
        2.0, ge=0, le=5.0, description="The disc grows by this many standard deviations of the track's position [1]."
    )
    growth_mps: float = Field(
        0.2, ge=0, le=2.0,
        description="The disc grows by this much per second of prediction (people do not keep their velocity) "
        "[m/s].",
    )
    max_omega: float = Field(1.0, ge=0, le=5.0, description="Turn-rate clip of the CVTR prediction [rad/s].")
    check_dt_s: float = Field(0.05, gt=0, le=0.5, description="Time step of the braking check [s].")
    candidates: int = Field(
        5, ge=2, le=20,
        description="Speeds tried, from the planner's command down to braking at the rate limit (equally spaced).",
    )
    range_m: float = Field(10.0, gt=0, le=50.0, description="People farther than this from the bed's CG are ignored [m].")
