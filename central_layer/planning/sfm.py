"""The SFM robot baseline: the bed as a social-force agent (Helbing & Molnar 1995).

A planner, not a model of people: the force laws (elliptical potential between people, field of
view weighting, walls; `schemas.social_force`) push on the bed's rectangle, distances taken from
its border, and the resulting desired CG velocity is followed like a vehicle (heading turned
towards the velocity, no crabbing), slowing while the rate-limited steering lags the curvature
the turn needs (as a driver does; without that the bed drove on straight into the end wall of the
L). The driving term is (v0 e - v) / tau. (The simulated people, `sim.pedestrians`, are a model
of people built on the same force laws.)
"""

from __future__ import annotations

import numpy as np

from schemas import kinematics as kin
from schemas.config.planning import MPCConfig, RobotConfig, SFMConfig
from schemas.geometry import HallwayGeometry, footprint_border_points, rect_point_closest, to_world, wrap_angle
from schemas.social_force import elliptic_repulsion, view_weight, wall_repulsion

# The SFM robot baseline's numbers (not in Helbing & Molnar 1995; chosen for the bed):
# spacing [m] of the footprint border points whose wall distances push the bed
_BORDER_SPACING_M = 0.25
# commanded yaw-rate cap [rad/s]: the yaw rate a vehicle-like bed reaches with symmetric steering at
# full lock is not the limit here (steering rate is); a comfortable 0.5 rad/s
_OMEGA_MAX = 0.5
# floor [m] of a norm that is divided by (a zero direction stays zero)
_NORM_FLOOR_M = 1e-9
# border-to-border separation [m] used for a person overlapping the footprint (finite force)
_MIN_GAP_M = 0.02
# below this SFM speed [m/s] the velocity has no direction: heading error 0
_HEADING_SPEED = 1e-6
# the bed creeps at >= this fraction of the SFM speed while its heading is far off or its steering lags
_CREEP_FRACTION = 0.1
# a steering lag below this [rad] is none
_LAG_EPS_RAD = 1e-6
# the yaw acceleration 2 v cos d d_rate / L is estimated with v >= this [m/s] and |d| <= this [rad]
# (so it stays away from 0 when standing or at full lock)
_ALPHA_MIN_SPEED = 0.1
_ALPHA_MAX_STEER = 1.2
# curvature [1/m] the steering can reach: |omega| <= this * v_x (an arc, 2 tan(d) / L at d ~ 61 deg)
_MAX_CURVATURE = 1.5
# below this SFM speed [m/s] the bed stands
_STAND_SPEED = 0.02
# |tan d| below this is straight steering (no slowing for an over-turn)
_STRAIGHT_TAN = 0.02
# slowest speed [m/s] the bed slows to while its steering turns more than wanted
_MIN_TURN_SPEED = 0.05
# floor of a wheel's cos(d) that is divided by (steering near +-pi/2)
_COS_FLOOR = 1e-3
# limit_input moves |h| to this fraction of the no-slip bound once it exceeds the trigger fraction
_NO_SLIP_TRIGGER = 0.99
_NO_SLIP_TARGET = 0.9
# blend factors tried from the candidate (1) back to u_prev (0) until the no-slip bound holds
_BLEND_STEPS = (1.0, 0.75, 0.5, 0.25, 0.0)


class SocialForcePlanner:
    """The SFM baseline for the bed: forces on the rectangle, then vehicle-like steering."""

    def __init__(self, robot: RobotConfig, mpc: MPCConfig, cfg: SFMConfig, hallway: HallwayGeometry):
        self.robot, self.mpc, self.cfg, self.hallway = robot, mpc, cfg, hallway
        self.du = np.array(robot.rate_bounds_per_step(mpc.t_s))
        self.u_max = np.array([robot.v_max, robot.v_max, robot.steer_max, robot.steer_max])
        self.border = footprint_border_points(robot.length_m, robot.width_m, _BORDER_SPACING_M)
        self.omega_max = _OMEGA_MAX

    def desired_velocity(self, pose: np.ndarray, v_now: np.ndarray, target: np.ndarray, v0: float,
                         humans: np.ndarray) -> np.ndarray:
        """SFM update of the CG velocity: v + T_s (driving + humans + walls), ``(2,)``."""
        c = self.cfg
        e = target - pose[:2]
        e = e / max(np.linalg.norm(e), _NORM_FLOOR_M)
        f = (v0 * e - v_now) / c.tau
        if len(humans):
            hp = humans[:, :2]
            closest, dist = rect_point_closest(pose, self.robot.length_m, self.robot.width_m, hp)
            r = closest - hp
            nr = np.linalg.norm(r, axis=1)
            # border-to-border separation: shrink r by the human radius
            r_eff = r * (np.maximum(nr - self.robot.human_radius_m, _MIN_GAP_M) / np.maximum(nr, _NORM_FLOOR_M))[:, None]
            vel = humans[:, 3:4] * np.stack([np.cos(humans[:, 2]), np.sin(humans[:, 2])], 1)
            fh = elliptic_repulsion(r_eff, vel * c.step_time, c.v0_ped, c.sigma_ped)
            w = view_weight(np.broadcast_to(e, r.shape), -r, c.half_fov_rad, c.out_of_view_weight)
            f = f + np.sum(w[:, None] * fh, 0)
        pts = to_world(pose, self.border)
        dist, _ = self.hallway.wall_distance(pts)
        j = np.argmin(dist, axis=0)                       # closest border point per wall
        dmin = dist[j, np.arange(dist.shape[1])]
        f = f + wall_repulsion(dmin[None], self.hallway.normals, c.u0_wall, c.r_wall)[0]
        v = v_now + self.mpc.t_s * f
        sp = np.linalg.norm(v)
        if sp > self.robot.v_max:
            v = v * (self.robot.v_max / sp)
        return v

    def command(self, pose: np.ndarray, u_prev: np.ndarray, target: np.ndarray, v0: float,
                humans: np.ndarray) -> np.ndarray:
        """Input ``(4,)`` within bounds, rate bounds and the no-slip bound."""
        pose = np.asarray(pose, dtype=float)
        u_prev = np.clip(np.asarray(u_prev, dtype=float), -self.u_max, self.u_max)
        v_now = kin.derivatives(pose, u_prev, self.robot.l_f, self.robot.l_r)[:2]
        v = self.desired_velocity(pose, v_now, target, v0, humans)
        speed = float(np.linalg.norm(v))
        err = float(wrap_angle(np.arctan2(v[1], v[0]) - pose[2])) if speed > _HEADING_SPEED else 0.0
        # Vehicle-like: drive along the heading (forward only, creeping at >= 10 % of the SFM speed
        # while the heading is far off), turn the heading towards the SFM velocity. (Reversing when the
        # SFM velocity points backwards was tried: it oscillates back and forth in front of people.)
        v_x = max(speed * np.cos(err), _CREEP_FRACTION * speed)
        # Like a driver, slow down while the rate-limited steering lags the curvature the turn needs:
        # pure-pursuit curvature towards the SFM velocity over the lookahead D, kappa* = 2 sin(err) / D,
        # symmetric steering d* = atan(kappa* L / 2); v_x <= max(0.1 |v|, D_c rate / |d* - d|), so the
        # steering catches up within D_c = steer_catchup_m (the bed does not drive on straight into a wall).
        steer_rate = self.du[2] / self.mpc.t_s
        d_need = np.arctan(np.sin(err) * self.robot.wheelbase / self.cfg.lookahead_m)
        lag = abs(d_need - 0.5 * (u_prev[2] - u_prev[3]))
        if v_x > 0 and lag > _LAG_EPS_RAD:
            v_x = min(v_x, max(_CREEP_FRACTION * speed, self.cfg.steer_catchup_m * steer_rate / lag))
        # The yaw rate can only change as fast as the steering turns (alpha = 2 v cos d d_rate / L):
        # command at most sqrt(2 alpha |err|) so the turn can be stopped in time (less overshoot).
        alpha = 2.0 * max(abs(v_x), _ALPHA_MIN_SPEED) * np.cos(min(abs(u_prev[2]), _ALPHA_MAX_STEER)) * steer_rate / self.robot.wheelbase
        w_lim = min(self.omega_max, np.sqrt(2.0 * alpha * abs(err)))
        omega = float(np.clip(self.cfg.k_heading * err, -w_lim, w_lim))
        # a vehicle turns on an arc: keep the curvature within what the steering can reach
        omega = float(np.clip(omega, -_MAX_CURVATURE * abs(v_x), _MAX_CURVATURE * abs(v_x)))
        if speed < _STAND_SPEED:
            v_x, omega = 0.0, 0.0
        u = kin.inverse_body_velocity(v_x, 0.0, omega, self.robot.l_f, self.robot.l_r)
        u = limit_input(u, u_prev, self.u_max, self.du, self.mpc.no_slip_bound)
        # Like a driver, slow down while the (rate-limited) steering turns more than wanted:
        # with symmetric steering d the yaw rate is omega = 2 v_x tan(d) / L.
        d = 0.5 * (u[2] - u[3])
        if abs(np.tan(d)) > _STRAIGHT_TAN and v_x > 0:
            v_need = omega * self.robot.wheelbase / (2.0 * np.tan(d))
            v_new = float(np.clip(v_need, _MIN_TURN_SPEED, v_x)) if v_need > 0 else _MIN_TURN_SPEED
            if v_new < v_x:
                u = u.copy()
                u[0] = v_new / max(np.cos(u[2]), _COS_FLOOR)
                u[1] = v_new / max(np.cos(u[3]), _COS_FLOOR)
                u = limit_input(u, u_prev, self.u_max, self.du, self.mpc.no_slip_bound)
        return u


def limit_input(u: np.ndarray, u_prev: np.ndarray, u_max: np.ndarray, du: np.ndarray, no_slip: float) -> np.ndarray:
    """Clip ``u`` to |u| <= u_max and |u - u_prev| <= du, then shrink the wheel speeds' disagreement
    h = v_f cos d_f - v_r cos d_r into the no-slip bound (moving both speeds towards their common
    longitudinal value by the same fraction keeps the rate bound if u_prev satisfied it)."""
    u = np.clip(np.clip(u, u_prev - du, u_prev + du), -u_max, u_max)
    h = kin.no_slip_residual(u)
    if abs(h) > _NO_SLIP_TRIGGER * no_slip:
        cf, cr = np.cos(u[2]), np.cos(u[3])
        wl = 0.5 * (u[0] * cf + u[1] * cr)
        target = np.sign(h) * _NO_SLIP_TARGET * no_slip
        vf = (wl + 0.5 * target) / max(cf, _COS_FLOOR)
        vr = (wl - 0.5 * target) / max(cr, _COS_FLOOR)
        cand = np.array([vf, vr, u[2], u[3]])
        # blend from u_prev (feasible if |h(u_prev)| within the bound) towards the candidate
        for a in _BLEND_STEPS:
            uu = np.clip(u_prev + a * (cand - u_prev), u_prev - du, u_prev + du)
            uu = np.clip(uu, -u_max, u_max)
            if abs(kin.no_slip_residual(uu)) <= no_slip:
                return uu
        return np.clip(u_prev, -u_max, u_max)
    return u
