"""Coverage as part of safety (`[central.coverage]`).

Each edge node sees a known floor area: the floor cells where a person's body
(the points at `view_heights_m` above the cell) projects into one of the
node's camera images. Where the bed's planned path over its braking distance
runs through free space that no live node sees, the central layer caps the
outgoing command's wheel speeds to `creep_mps` (approached at the wheel rate
limit). SI units: m, s, m/s, m/s^2.
"""

from __future__ import annotations

from pydantic import Field, field_validator

from schemas.config.base import Section


class CoverageConfig(Section):
    """Creep where no live edge node sees the bed's path."""

    enabled: bool = Field(True, description="Cap the command to creep_mps where the path is not covered.")
    creep_mps: float = Field(0.15, ge=0, le=1.0, description="Wheel-speed cap on an uncovered path [m/s].")
    cell_m: float = Field(0.2, gt=0.02, le=2.0, description="Side of the floor cells of the coverage map [m].")
    view_heights_m: tuple[float, ...] = Field(
        (0.9, 1.5), min_length=1,
        description="A camera sees a floor cell when the points at all these heights above it are in its image "
        "(hips and shoulders: enough joints for a detection) [m].",
    )
    image_margin_px: float = Field(8.0, ge=0, description="Border of the image that does not count as seen [px].")
    margin_m: float = Field(
        0.3, ge=0, le=3.0, description="The bed's footprint inflated by this when checked against coverage [m]."
    )
    reaction_time_s: float = Field(0.3, ge=0, le=2.0, description="Latency before the bed starts braking [s].")
    decel_mps2: float = Field(0.8, gt=0, le=10.0, description="Braking deceleration assumed [m/s^2].")

    @field_validator("view_heights_m")
    @classmethod
    def _heights(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not all(0.0 <= h <= 3.0 for h in v):
            raise ValueError(f"central.coverage.view_heights_m must lie in [0, 3] m, got {list(v)}")
        return v
