"""Settings of the central layer's perception (the `[tracker]` and `[central]` sections).

`TrackerConfig` parameterises the delay-aware multi-target tracker of
`central_layer/` (cross-node association, multi-view fusion, the CVTR EKF
`[x, y, yaw, v, omega]`, track management, out-of-order re-filtering and the
per-node clock-offset estimator). `CentralConfig` parameterises the central
layer process (`sapcope central`): publish rate, mode, planner rate, robot.

All times in seconds, distances in metres, angles in radians.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from schemas.config.base import Section
from schemas.config.coverage import CoverageConfig


class TrackerConfig(Section):
    """Delay-aware multi-target tracker of people and the robot."""

    # --- CVTR process noise: an IMM of a steady and a manoeuvre model -------
    # (continuous white acceleration / yaw acceleration along the heading and a
    # lateral random walk; see central_layer/ekf.py process_noise)
    accel_sigma: float = Field(
        0.15, gt=0, description="Steady model: person longitudinal acceleration noise (m/s^2/sqrt(Hz))."
    )
    yaw_accel_sigma: float = Field(
        0.2, gt=0, description="Steady model: person yaw acceleration noise (rad/s^2/sqrt(Hz))."
    )
    lateral_sigma: float = Field(
        0.02, ge=0, description="Steady model: person lateral position random walk (m/sqrt(s))."
    )
    maneuver_accel_sigma: float = Field(
        1.5, gt=0, description="Manoeuvre model (stops, starts): longitudinal acceleration noise."
    )
    maneuver_yaw_accel_sigma: float = Field(
        2.0, gt=0, description="Manoeuvre model (turns): yaw acceleration noise."
    )
    maneuver_lateral_sigma: float = Field(
        0.3, ge=0, description="Manoeuvre model (sidesteps): lateral random walk."
    )
    maneuver_rate_hz: float = Field(
        0.3, gt=0, description="IMM switching rate steady -> manoeuvre (1/s)."
    )
    steady_rate_hz: float = Field(
        1.0, gt=0, description="IMM switching rate manoeuvre -> steady (1/s)."
    )
    robot_accel_sigma: float = Field(0.3, gt=0, description="Robot steady-model acceleration noise.")
    robot_yaw_accel_sigma: float = Field(0.3, gt=0, description="Robot steady-model yaw acceleration noise.")
    robot_lateral_sigma: float = Field(
        0.05, ge=0, description="Robot steady-model lateral random walk (the bed moves omnidirectionally)."
    )
    robot_maneuver_factor: float = Field(
        4.0, ge=1.0, description="Robot manoeuvre-model noise = steady-model noise x this."
    )
    # --- measurement noise floors ---------------------------------------------
    pos_sigma_floor_m: float = Field(
        0.04, gt=0, description="Lower bound of a detection's position standard deviation (m)."
    )
    yaw_sigma_floor_rad: float = Field(
        0.08, gt=0, description="Lower bound of a detection's yaw standard deviation (rad)."
    )
    yaw_sigma_max_rad: float = Field(
        1.0, gt=0, description="Yaw measurements less certain than this are not used (rad)."
    )
    # --- gating -------------------------------------------------------------
    gate_chi2: float = Field(
        13.8, gt=0, description="Track-to-detection gate on the 2-dof position Mahalanobis distance (99.9 %)."
    )
    yaw_gate_chi2: float = Field(
        9.0,
        gt=0,
        description="Yaw innovation gate (1 dof); a larger innovation (e.g. a front/back flip) updates position only.",
    )
    assoc_gate_chi2: float = Field(
        13.8, gt=0, description="Cross-node detection-to-detection gate (2 dof) for multi-view fusion."
    )
    assoc_gate_m: float = Field(
        0.8, gt=0, description="Cross-node detections farther apart than this are never the same object (m)."
    )
    # --- track management ------------------------------------------------------
    confirm_hits: int = Field(3, ge=1, description="Updates needed before a tentative track is confirmed.")
    tentative_timeout_s: float = Field(
        0.5, gt=0, description="A tentative track not updated for this long is deleted."
    )
    coast_timeout_s: float = Field(
        1.5, gt=0, description="A confirmed track not updated for this long is deleted (short occlusions survive)."
    )
    output_coast_s: float = Field(
        0.6,
        gt=0,
        description="Tracks without an update for this long (data time) are kept for re-association but not published.",
    )
    max_pos_sigma_m: float = Field(
        1.5, gt=0, description="A track whose position standard deviation exceeds this is deleted."
    )
    init_speed_sigma: float = Field(1.0, gt=0, description="Speed standard deviation of a new track (m/s).")
    init_omega_sigma: float = Field(0.6, gt=0, description="Turn-rate standard deviation of a new track (rad/s).")
    birth_min_score: float = Field(
        0.3, ge=0, le=1, description="Detections scoring below this update tracks but never start one."
    )
    # --- delays ---------------------------------------------------------------
    history_s: float = Field(
        1.0, gt=0, description="State history kept for re-filtering late / out-of-order detections."
    )
    max_latency_s: float = Field(
        1.0, gt=0, description="Detections older than this (capture to processing) are dropped and counted."
    )
    fusion_window_s: float = Field(
        0.02,
        ge=0,
        description="Detections of different nodes captured within this window are fused by multi-view MLE.",
    )
    # --- clocks ---------------------------------------------------------------
    clock_offsets_s: dict[str, float] = Field(
        default_factory=dict,
        description="Configured clock offset per node id (node stamp minus CL time, s); missing nodes: 0.",
    )
    estimate_clock_offsets: bool = Field(True, description="Estimate the per-node clock offsets online.")
    clock_update_period_s: float = Field(
        1.0, gt=0, description="How often (data time) the online clock-offset estimate is revised."
    )
    clock_min_speed: float = Field(
        0.3, ge=0, description="Only tracks faster than this (m/s) inform the clock-offset estimate."
    )
    clock_gain: float = Field(
        1.0, gt=0, le=1, description="Fraction of the (recursively weighted) measured offset applied per revision."
    )
    clock_max_offset_s: float = Field(
        0.5, gt=0, description="Estimated offsets are clipped to +- this (s)."
    )

    @model_validator(mode="after")
    def _check(self) -> "TrackerConfig":
        if self.coast_timeout_s < self.tentative_timeout_s:
            raise ValueError("tracker.coast_timeout_s must be >= tracker.tentative_timeout_s")
        for node, off in self.clock_offsets_s.items():
            if not math.isfinite(off) or abs(off) > self.clock_max_offset_s:
                raise ValueError(
                    f"tracker.clock_offsets_s.{node} = {off}: must be finite and within "
                    f"+-clock_max_offset_s ({self.clock_max_offset_s} s)"
                )
        return self


class CentralConfig(Section):
    """The central-layer process (`sapcope central`)."""

    mode: Literal["delay_aware", "baseline"] = Field(
        "delay_aware",
        description="delay_aware: tracking with delay compensation; baseline: raw fused detections (the paper's baseline).",
    )
    publish_rate_hz: float = Field(20.0, ge=10.0, le=200.0, description="Tracks publish rate (Hz, >= 10).")
    planner_rate_hz: float = Field(10.0, gt=0, le=100.0, description="Planner step rate (Hz).")
    robot_id: str = Field("bed1", min_length=1, description="Robot whose state is consumed and which is planned for.")
    planner_method: Literal["proposed", "mpc_pf", "sfm"] = Field(
        "proposed", description="Planner run by the central layer."
    )
    node_timeout_s: float = Field(
        1.0, gt=0, description="A node silent for this long counts as gone (coverage degraded) even if alive."
    )
    robot_state_timeout_s: float = Field(
        0.5, gt=0, description="No RobotState for this long: the planner is not stepped."
    )
    command_key: Path | None = Field(
        None,
        description="Ed25519 private key (PEM, readable by the central layer only) that signs every PlanCommand "
        "(the bridges hold the public key, bridge.command_public_key). Unset: commands go unsigned.",
    )
    command_valid_s: float = Field(
        0.5, gt=0, le=5.0, description="PlanCommand.valid_until = plan time + this (the bridge stops after it)."
    )
    route: tuple[tuple[float, float], ...] = Field(
        ((1.5, 0.0), (14.25, 0.0), (14.25, 8.5)),
        min_length=2,
        description="Robot route waypoints [[x, y], ...] (m): start, goal 1, goal 2.",
    )
    coverage: CoverageConfig = CoverageConfig()
