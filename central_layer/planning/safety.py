"""Braking-safe command filter (passive safety; `[safety]`, ``schemas.config.safety``).

The planner's command u (4,) [v_f, v_r, d_f, d_r] goes out only if, from the bed's pose and its
last input u_prev, the bed can still stop inside its rate limits before its footprint reaches any
tracked person's predicted disc. Contact with a person who walks into a standing bed is not the
bed's doing; contact while it moves is (passive safety: only the braking manoeuvre, up to the
stop, is checked).

Candidates. s = braking at the rate limit from u_prev (both wheel speeds scaled by one factor
down by du = a T_s, steering held); c_i = s + alpha_i (u - s), alpha_i = 1, ..., 0 equally spaced
(a convex combination of two inputs inside the rate box stays inside it). The first safe c_i
goes out; none safe: s (brake at the rate limit).

Braking manoeuvre of a candidate c, max wheel speed v(tau) (tau from now):
    tau <= t_h = T_s + reaction:  v = v0 + clip(v_c - v0, -a tau, a tau)   (rate-limited to c, held)
    tau >  t_h:                   v = max(0, v(t_h) - a (tau - t_h))          (braking at a)
with v0 = max|u_prev wheels|, v_c = max|c wheels|. Wheel speeds scale together at fixed steering,
so the CG moves along the arc of the unit input c^ = c / v_c with the pseudo-distance
sigma(tau) = int_0^tau v: with course theta0 = psi0 + atan2(vy^, vx^), CG speed
|v^| = |(vx^, vy^)| and yaw rate w^ per unit wheel speed (paper eqs. 8-11 at psi = 0),
    psi = psi0 + w^ sigma
    X = X0 + |v^| / w^ (sin(theta0 + w^ sigma) - sin theta0),  Y = Y0 - |v^| / w^ (cos(theta0 + w^ sigma) - cos theta0)
(straight line X0 + |v^| sigma cos theta0, ... when |w^| ~ 0).

People: CVTR (``prediction.predict_cvtr``) on the same time grid; disc radius
    r(tau) = r_h + margin + k sigma_pos + g tau.
A candidate is unsafe if at some grid time with v(tau) > 0 the footprint-to-disc clearance
d(tau) = dist(footprint(tau), p(tau)) - r(tau) < 0 while dist(tau) < dist(0) (the bed gets closer
to that person than now: moving away from someone already near is allowed). People farther from
the CG than half the footprint's diagonal + r(tau_max) + (v_person + v_max) tau_max can not reach it
within the manoeuvre and are not checked; the planner's command is checked first, the slower
candidates only when it is unsafe.

The check runs compiled (``safety_kernel.first_safe``, candidate by candidate, stopping at the
first safe one; its numpy specification is tests/reference/safety_kernel_spec.py). Pure core: numpy in,
dataclass out, time is not read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from central_layer.planning import safety_kernel
from schemas import kinematics as kin
from schemas.config.planning import RobotConfig
from schemas.config.safety import SafetyConfig

_EPS_V = 1e-3      # m/s: below this the bed counts as standing
_EPS_D = 1e-3      # m: "closer than now"


@dataclass(frozen=True)
class SafetyDecision:
    """u ``(4,)`` the command to send; alpha (1 = the planner's command, 0 = braking at the rate limit);
    reason "clear" (unchanged) | "slowed" | "brake" (no candidate safe: braking at the rate limit) |
    "disabled"; nearest_m: smallest predicted clearance d(tau) over the chosen manoeuvre while moving
    (inf if nobody); stop_s: time to standstill of the chosen manoeuvre."""

    u: np.ndarray
    alpha: float
    reason: str
    nearest_m: float
    stop_s: float


class BrakingSafetyFilter:
    """See module docstring. ``check(pose, u_prev, u, humans, pos_std)`` -> ``SafetyDecision``."""

    def __init__(self, robot: RobotConfig, t_s: float, cfg: SafetyConfig):
        self.robot, self.cfg, self.t_s = robot, cfg, float(t_s)
        self.decel = min(cfg.decel_mps2, robot.rate_bounds_per_second(t_s)[0], robot.rate_bounds_per_second(t_s)[1])
        self.du = self.decel * self.t_s
        self.t_hold = self.t_s + cfg.reaction_time_s
        n = int(np.ceil((self.t_hold + robot.v_max / self.decel) / cfg.check_dt_s)) + 1
        self.tau = cfg.check_dt_s * np.arange(n + 1)                         # (K+1,)
        self.alphas = np.linspace(1.0, 0.0, cfg.candidates)                   # (C,)
        self.interventions = {"slowed": 0, "brake": 0}
        self.checks = 0
        pr = np.zeros(safety_kernel.N_PARAMS)
        K = safety_kernel
        pr[[K.P_LF, K.P_LR, K.P_HALF_L, K.P_HALF_W, K.P_RH, K.P_MARGIN, K.P_SIGMA_K, K.P_GROWTH, K.P_MAX_OMEGA,
            K.P_DT, K.P_STEPS, K.P_THOLD, K.P_DECEL, K.P_STEER_EPS, K.P_EPS_V, K.P_EPS_D]] = (
            robot.l_f, robot.l_r, 0.5 * robot.length_m, 0.5 * robot.width_m, robot.human_radius_m, cfg.margin_m,
            cfg.sigma_k, cfg.growth_mps, cfg.max_omega, cfg.check_dt_s, len(self.tau), self.t_hold, self.decel,
            kin.STEER_EPS, _EPS_V, _EPS_D)
        self._params = pr

    # ------------------------------------------------------------------
    def stop_input(self, u_prev: np.ndarray) -> np.ndarray:
        """Braking at the rate limit: both wheel speeds scaled by one factor, max |v| down by du; steering held."""
        u = np.array(u_prev, dtype=float)
        vmax = float(np.max(np.abs(u[:2])))
        u[:2] *= 0.0 if vmax <= self.du else 1.0 - self.du / vmax
        return u

    def speed_profiles(self, v0: float, vc: np.ndarray) -> np.ndarray:
        """Max wheel speed v(tau) ``(C, K+1)`` for candidate speeds ``vc (C,)`` (module docstring)."""
        a, tau, th = self.decel, self.tau[None, :], self.t_hold
        vc = np.asarray(vc, float)[:, None]
        v1 = v0 + np.clip(vc - v0, -a * np.minimum(tau, th), a * np.minimum(tau, th))
        vh = v0 + np.clip(vc - v0, -a * th, a * th)
        return np.where(tau <= th, v1, np.maximum(vh - a * (tau - th), 0.0))

    def check(self, pose, u_prev, u, humans, pos_std=None) -> SafetyDecision:
        """Filter the command ``u (4,)`` given the pose ``(3,)``, the last input ``u_prev (4,)``, people
        ``humans (H, 5)`` [x, y, yaw, v, omega] and their position std ``pos_std (H,)`` [m] (0 if None)."""
        u = np.asarray(u, float)
        u_prev = np.asarray(u_prev, float)
        self.checks += 1
        if not self.cfg.enabled:
            return SafetyDecision(u.copy(), 1.0, "disabled", float("inf"), 0.0)
        pose = np.asarray(pose, float)
        h = np.asarray(humans, float).reshape(-1, 5)
        std = np.zeros(len(h)) if pos_std is None else np.asarray(pos_std, float).reshape(-1)
        keep = self.reachable(pose, h, std)
        h, std = h[keep], std[keep]
        s = self.stop_input(u_prev)
        if not len(h):
            v = self.speed_profiles(float(np.max(np.abs(u_prev[:2]))), np.array([np.max(np.abs(u[:2]))]))
            return SafetyDecision(u.copy(), 1.0, "clear", float("inf"), float(self._stop_time(v)[0]))
        cands = np.ascontiguousarray(s[None, :] + self.alphas[:, None] * (u - s)[None, :])   # (C,4)
        out = np.empty(2)
        i = int(safety_kernel.first_safe(np.ascontiguousarray(pose), np.ascontiguousarray(u_prev), cands,
                                         np.ascontiguousarray(h), np.ascontiguousarray(std, dtype=float),
                                         self._params, out))
        if i == 0:
            return SafetyDecision(u.copy(), 1.0, "clear", float(out[0]), float(out[1]))
        reason = "slowed" if i < len(cands) else "brake"
        i = min(i, len(cands) - 1)
        self.interventions[reason] += 1
        return SafetyDecision(cands[i].copy(), float(self.alphas[i]), reason, float(out[0]), float(out[1]))

    def reachable(self, pose: np.ndarray, h: np.ndarray, std: np.ndarray) -> np.ndarray:
        """People who may reach the footprint within the longest manoeuvre ``(H,)`` bool: within range_m of
        the CG and |p - X0| <= half diagonal + r(tau_max) + (v_p + v_max) tau_max."""
        c = self.cfg
        tmax = float(self.tau[-1])
        reach = (0.5 * np.hypot(self.robot.length_m, self.robot.width_m) + self.robot.human_radius_m + c.margin_m
                 + c.sigma_k * std + c.growth_mps * tmax + (np.abs(h[:, 3]) + self.robot.v_max) * tmax)
        dcg = np.linalg.norm(h[:, :2] - pose[:2], axis=1)
        return (dcg <= c.range_m) & (dcg <= reach)

    def _stop_time(self, v: np.ndarray) -> np.ndarray:
        """Time to standstill per candidate ``(C,)``: the grid time after the last moving sample."""
        moving = v > _EPS_V
        last = np.where(moving.any(1), v.shape[1] - 1 - np.argmax(moving[:, ::-1], 1), -1)
        return np.where(last >= 0, self.tau[np.minimum(last + 1, v.shape[1] - 1)], 0.0)

    def stopping_distance(self, v: float) -> float:
        """Distance [m] the bed covers from wheel speed v: v t_h + v^2 / (2 a) (the MPC's 'constraint' mode)."""
        v = abs(float(v))
        return v * self.t_hold + v * v / (2.0 * self.decel)
