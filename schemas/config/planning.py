"""Planning sections: the bed (`[robot]`), the MPC (`[mpc]`), the personal-space
field (`[ps_field]`) and the baselines (`[baselines]`).

Defaults are the paper's table where the paper gives a value (l_f = l_r = 1.2 m,
|v| <= 0.7 m/s, |delta| <= pi/2, rate bounds [1, 1, pi/24, pi/24], T_s = 0.1 s,
N_p = 20, N_c = 10, no-slip bound 0.1, s_xx = 2 s_yy); everything else is a
documented engineering choice, marked "not in the paper".
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, field_validator, model_validator

from schemas.config.base import Section


class RobotConfig(Section):
    """Geometry and actuator limits of the four-input bed u = [v_f, v_r, d_f, d_r]."""

    l_f: float = Field(1.2, gt=0, le=5, description="Distance CG -> front axle [m] (paper: 1.2).")
    l_r: float = Field(1.2, gt=0, le=5, description="Distance CG -> rear axle [m] (paper: 1.2).")
    length_m: float = Field(2.6, gt=0, le=10, description="Footprint length along the body x axis, centred on the CG [m].")
    width_m: float = Field(1.0, gt=0, le=5, description="Footprint width along the body y axis, centred on the CG [m].")
    v_max: float = Field(0.7, gt=0, le=5, description="Bound on |v_f| and |v_r| [m/s] (paper: 0.7).")
    steer_max: float = Field(
        math.pi / 2, gt=0, le=math.pi / 2, description="Bound on |d_f| and |d_r| [rad] (paper: pi/2)."
    )
    rate_bounds: tuple[float, float, float, float] = Field(
        (1.0, 1.0, math.pi / 24, math.pi / 24),
        description="Input-rate bounds for [v_f, v_r, d_f, d_r] (paper: [1, 1, pi/24, pi/24]); unit set by rate_bounds_unit.",
    )
    rate_bounds_unit: Literal["per_second", "per_step"] = Field(
        "per_second",
        description="Reading of rate_bounds: 'per_second' = m/s^2 and rad/s (the paper's table units; the per-step "
        "bound is rate_bounds * T_s), 'per_step' = the change allowed between two consecutive inputs.",
    )
    footprint_spacing_m: float = Field(
        0.45, gt=0.05, le=2.0,
        description="Max spacing of the points sampled on the footprint border where the PS field is evaluated [m] "
        "(not in the paper).",
    )
    human_radius_m: float = Field(
        0.25, gt=0, le=1.0, description="Radius of the human disc used for clearance and collision checks [m]."
    )

    @field_validator("rate_bounds")
    @classmethod
    def _positive_rates(cls, v: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        if any((not math.isfinite(r)) or r <= 0 for r in v):
            raise ValueError(f"robot.rate_bounds must be 4 finite values > 0, got {v}")
        return v

    @model_validator(mode="after")
    def _axles_inside(self) -> "RobotConfig":
        if self.l_f > self.length_m or self.l_r > self.length_m:
            raise ValueError(
                f"robot.l_f ({self.l_f}) and robot.l_r ({self.l_r}) must not exceed robot.length_m ({self.length_m})"
            )
        return self

    @property
    def wheelbase(self) -> float:
        return self.l_f + self.l_r

    def rate_bounds_per_step(self, t_s: float) -> tuple[float, float, float, float]:
        """Allowed change of each input between two consecutive planner steps of length ``t_s``."""
        if self.rate_bounds_unit == "per_step":
            return self.rate_bounds
        return tuple(r * t_s for r in self.rate_bounds)  # type: ignore[return-value]

    def rate_bounds_per_second(self, t_s: float) -> tuple[float, float, float, float]:
        """Rate bounds as derivatives (m/s^2, rad/s)."""
        if self.rate_bounds_unit == "per_second":
            return self.rate_bounds
        return tuple(r / t_s for r in self.rate_bounds)  # type: ignore[return-value]


class OSQPSettings(Section):
    """Settings passed to osqp.OSQP.setup (see the OSQP documentation)."""

    eps_abs: float = Field(1e-3, gt=0, le=1e-1, description="Absolute tolerance.")
    eps_rel: float = Field(1e-3, gt=0, le=1e-1, description="Relative tolerance.")
    max_iter: int = Field(
        300, ge=10, le=100000,
        description="ADMM iterations per planner step (the real-time budget; ~20 us each for the bed's QP). "
        "A step that spends it continues from its iterate at the next step (dual warm start) and uses the "
        "iterate now only if it meets accept_prim_res.",
    )
    accept_prim_res: float = Field(
        0.005, gt=0, le=0.1,
        description="An iterate that ran out of max_iter is used when its constraint violation "
        "(OSQP's primal residual, inf-norm, in the constraints' units) is at most this; else the "
        "planner falls back to its shifted previous plan. 0.005 keeps the no-slip margin.",
    )
    polish: bool = Field(False, description="Solution polishing (costs an extra factorisation).")
    adaptive_rho: bool = Field(True, description="Adapt the ADMM step size rho.")
    adaptive_rho_interval: int = Field(
        50, ge=0, le=10000,
        description="Iterations between rho updates (0: OSQP picks it from its setup time, which makes the "
        "iteration counts depend on the machine's load).",
    )
    rho: float = Field(0.1, gt=0, description="Initial ADMM step size.")
    check_termination: int = Field(10, ge=1, description="Check termination every this many iterations.")


class RecoveryConfig(Section):
    """Recovery from a wedge (not in the paper). With N_c = 10 moves at pi/24 rad/s the MPC can change
    the steering by only 7.5 deg within its plan, so a bed whose corner touches a wall with its
    heading into it sees no feasible progress and stands still (a local minimum). When the route
    progress stalls for ``stuck_time_s`` with the heading into a wall within ``wall_dist_m`` (and nobody
    within ``human_clear_m``, for 3 stuck times at most), the planner pulls the reference back along the
    route (reversing allowed whatever ``allow_reverse`` says) until the bed is ``backoff_m`` behind (twice,
    three times as far when it sticks again at the same place), then creeps past the place at ``speed``
    (see ``central_layer.planning.recovery``)."""

    enabled: bool = Field(True, description="Detect the wedge and back out of it.")
    stuck_time_s: float = Field(
        3.0, gt=0, le=60, description="Stalled for this long (progress < stuck_progress_m) and wedged -> recover [s]."
    )
    stuck_progress_m: float = Field(0.15, gt=0, le=2, description="Route progress that counts as moving [m].")
    wall_dist_m: float = Field(
        0.15, gt=0, le=1, description="Wedged: the footprint moved 0.3 m ahead along its heading would come this close to a wall "
        "(corners; inner wall corners) and closer than now [m]."
    )
    human_clear_m: float = Field(
        2.0, ge=0, le=10,
        description="Not while a person is this close to the footprint (border to border) [m]: standing for "
        "people passing is yielding, not a wedge.",
    )
    backoff_m: float = Field(0.8, gt=0, le=5, description="How far back along the route the reference is pulled [m].")
    speed: float = Field(
        0.25, gt=0, le=1, description="Reversing speed of the pulled-back reference, and the creep speed past the "
        "place afterwards [m/s].",
    )
    timeout_s: float = Field(10.0, gt=0, le=60, description="A recovery ends after this long at the latest [s].")


class MPCConfig(Section):
    """The socially-aware MPC (paper eqs. 16-23) and its reference."""

    t_s: float = Field(0.1, gt=0, le=1.0, description="Sampling time T_s [s] (paper: 0.1).")
    n_p: int = Field(20, ge=2, le=200, description="Prediction horizon N_p [steps] (paper: 20).")
    n_c: int = Field(10, ge=1, le=200, description="Control horizon N_c [steps] (paper: 10); inputs are held after it.")
    q: tuple[float, float, float] = Field(
        (2.0, 2.0, 5.0), description="Tracking weights Q on [X, Y, psi] errors (J2) [1/m^2, 1/m^2, 1/rad^2]."
    )
    r: float = Field(0.5, ge=0, description="Steering weight R on d_f^2 + d_r^2 (J3) [1/rad^2].")
    t: float = Field(1.0, ge=0, description="Wheel-speed weight T on (v - v_ref)^2 (J3) [s^2/m^2].")
    ps_weight: float = Field(
        15.0, ge=0,
        description="Weight of the personal-space cost J1 (per human, per horizon step, averaged over footprint "
        "points). 30 made the bed swerve towards the wall while people passed and stand wedged there; 15 passes "
        "them with the same clearance (planner bench 4p/6p).",
    )
    rate_weight: tuple[float, float, float, float] = Field(
        (0.5, 0.5, 5.0, 5.0), description="Small quadratic weight on input changes (not in the paper; smooths jerk).",
    )
    no_slip_bound: float = Field(
        0.1, gt=0, le=1.0, description="Bound on |h(u)|, h = v_f cos d_f - v_r cos d_r, linearised (paper: 0.1) [m/s]."
    )
    wall_margin_m: float = Field(0.05, ge=0, le=0.5, description="Margin kept between footprint corners and walls [m].")
    wall_slack_weight: float = Field(
        2000.0, gt=0, description="Quadratic penalty on the wall-constraint slack (soft walls keep the QP feasible)."
    )
    human_clearance_m: float = Field(
        0.15, ge=0, le=2.0,
        description="Soft constraint: border-to-border clearance kept from each predicted human disc "
        "(robot.human_radius_m), linearised per step (not in the paper, which relies on the PS cost alone) [m].",
    )
    max_constrained_humans: int = Field(
        8, ge=0, le=64, description="The nearest this many humans get the clearance constraint (fixed QP size)."
    )
    human_slack_weight: float = Field(500.0, gt=0, description="Quadratic penalty on the human-clearance slack.")
    prox_weight: float = Field(
        0.05, ge=0, description="Proximal weight on state deviation from the linearisation point (trust region)."
    )
    human_range_m: float = Field(10.0, gt=0, description="Humans farther than this from the robot are ignored [m].")
    goal_tolerance_m: float = Field(0.3, gt=0, description="The route is done within this distance of its last point [m].")
    v_ref: float = Field(0.55, gt=0, description="Cruise speed of the reference profile [m/s] (not above robot.v_max).")
    ref_accel: float = Field(0.25, gt=0, description="Acceleration/deceleration of the reference speed profile [m/s^2].")
    ref_yaw_rate: float = Field(0.2, gt=0, description="Yaw-rate cap that slows the reference in the turn [rad/s].")
    turn_radius_m: float = Field(2.5, gt=0, description="Radius of the arc that rounds the route's corner [m].")
    lane_offset_m: float = Field(
        0.5, ge=0, le=2.0,
        description="Keep-right offset of the route from the waypoint polyline [m]: oncoming people get the wide "
        "side of the hallway (a social convention, not in the paper; used by every method).",
    )
    v_ref_min: float = Field(0.1, gt=0, description="Reference speed at the route's start (so it can leave) [m/s].")
    speed_margin: float = Field(
        0.1, ge=0, le=1.0,
        description="Wheel speeds are bounded by the reference speed profile + this margin [m/s] (the profile is a "
        "speed limit, e.g. in the turn; not in the paper).",
    )
    allow_reverse: bool = Field(
        False,
        description="Allow negative wheel speeds (driving backwards). Off by default: the bed yields by slowing, "
        "stopping and moving aside rather than reversing into the people behind it (not in the paper).",
    )
    fallback_steps: int = Field(
        5, ge=0, description="How many consecutive failed solves may reuse the shifted previous plan before stopping."
    )
    osqp: OSQPSettings = Field(default_factory=OSQPSettings, description="OSQP solver settings.")
    recovery: RecoveryConfig = Field(default_factory=RecoveryConfig, description="Wedge recovery (`[mpc.recovery]`).")

    @model_validator(mode="after")
    def _horizons(self) -> "MPCConfig":
        if self.n_c > self.n_p:
            raise ValueError(f"mpc.n_c ({self.n_c}) must be <= mpc.n_p ({self.n_p})")
        if any(w < 0 or not math.isfinite(w) for w in (*self.q, *self.rate_weight)):
            raise ValueError("mpc.q and mpc.rate_weight must be finite and >= 0")
        if self.v_ref_min > self.v_ref:
            raise ValueError(f"mpc.v_ref_min ({self.v_ref_min}) must be <= mpc.v_ref ({self.v_ref})")
        return self


class PSFieldConfig(Section):
    """Asymmetric personal-space field (paper eqs. 12-15).

    s_xx and s_yy are read as length scales (standard deviations, metres): the
    covariances are Sf = diag(s_xx^2, s_yy^2), Sr = diag(s_yy^2, s_yy^2), so with
    s_xx = 2 s_yy every iso-contour reaches twice as far in front of the person
    as behind or to the sides.
    """

    s_yy: float = Field(0.8, gt=0, le=5, description="Lateral/rear length scale s_yy [m].")
    front_ratio: float = Field(2.0, gt=0, le=10, description="s_xx / s_yy (paper: s_xx = 2 s_yy).")
    k: float = Field(4.0, gt=0, le=100, description="Front/rear blend steepness k in gamma = (tanh(k d_x / 2) + 1)/2 [1/m].")

    @property
    def s_xx(self) -> float:
        return self.front_ratio * self.s_yy


class SFMConfig(Section):
    """Social force model of Helbing & Molnar (1995) driving the robot baseline.

    Defaults are the published values (relaxation time tau = 0.5 s, pedestrian
    potential V0 = 2.1 m^2/s^2 with sigma = 0.3 m and step time dt = 2 s, boundary
    range R = 0.2 m, field of view 2 phi = 200 deg with out-of-view weight c = 0.5)
    except the boundary strength U0, scaled down for the bed (see u0_wall).
    """

    tau: float = Field(0.5, gt=0, description="Relaxation time towards the desired velocity [s].")
    v0_ped: float = Field(2.1, ge=0, description="Pedestrian repulsive potential strength V0 [m^2/s^2].")
    sigma_ped: float = Field(0.3, gt=0, description="Pedestrian potential range sigma [m].")
    step_time: float = Field(2.0, gt=0, description="Step time dt of the elliptical potential [s].")
    u0_wall: float = Field(
        2.0, ge=0,
        description="Wall potential strength U0 [m^2/s^2]. HM's 10 (for a pedestrian) overwhelms the bed's ~1 m/s^2 "
        "driving term when taken from the rectangle's border and makes the bed bounce between the walls; 2 keeps it "
        "off the walls without that.",
    )
    r_wall: float = Field(0.2, gt=0, description="Wall potential range R [m].")
    half_fov_rad: float = Field(math.radians(100.0), gt=0, le=math.pi, description="Half field of view phi [rad].")
    out_of_view_weight: float = Field(0.5, ge=0, le=1, description="Weight c of forces from behind.")
    lookahead_m: float = Field(2.5, gt=0, description="Distance along the route of the point the desired velocity aims at [m].")
    k_heading: float = Field(0.5, gt=0, description="Heading gain: yaw-rate command = k * heading error [1/s].")
    steer_catchup_m: float = Field(
        0.5, gt=0, le=10,
        description="The vehicle-like bed slows so that its rate-limited steering reaches the curvature the "
        "SFM velocity needs within this distance [m] (a driver slowing for a turn; not in HM 1995).",
    )


class SymmetricPFConfig(Section):
    """Symmetric potential field of Rasekhipour et al. (2016) for the MPC+PF baseline.

    Omega_sym = exp(-|d|^2 / (2 sigma^2)), the same MPC with this field in place of
    the PS field. sigma defaults to the geometric mean of the PS field's front and
    side length scales (equal area to the PS field's front lobe).
    """

    sigma_m: float = Field(1.13, gt=0, le=5, description="Isotropic length scale sigma [m].")
    weight: float = Field(15.0, ge=0, description="Weight of the field term (same role and value as mpc.ps_weight).")


class BaselinesConfig(Section):
    """Parameters of the two baselines."""

    sfm: SFMConfig = Field(default_factory=SFMConfig, description="Social force model (Helbing & Molnar 1995).")
    pf: SymmetricPFConfig = Field(default_factory=SymmetricPFConfig, description="MPC + symmetric potential field.")
