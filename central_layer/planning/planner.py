"""The planner of one robot: route following with the socially-aware MPC
(``proposed``), the MPC with a symmetric potential field (``mpc_pf``,
Rasekhipour et al. 2016) or the social force model (``sfm``, Helbing & Molnar 1995).
The MPC methods back out of a wedge at a wall (``recovery.WedgeRecovery``).

Reversing. With ``mpc.allow_reverse`` the MPC may plan negative wheel speeds to correct its approach
to a wall (a late turn at the end wall of the L), but not to evade people: while anybody is within
``mpc.recovery.human_clear_m`` of the footprint, now or predicted over the horizon, the wheel speeds
stay >= 0 (``forward_only``) and the bed yields by slowing, stopping and moving aside. At pi/24 rad/s of
steering a sidestep does not fit into the 2 s horizon, so an MPC allowed to back away keeps its
clearance from people walking at it (predicted at constant velocity) by reversing at up to v_max, and
goes on reversing while they come (a receding bed also repels them less): in the 6p scenario, seed 1,
every live run (6 of 6, with and without network delay) backed 2.4-2.6 m down the hallway to its
start, where the people were going, and they walked past it there to their goals (2.4-3.9 s within
0.45 m of it). The wedge recovery still reverses (after waiting for people nearby).

Passive safety (``[safety]``, ``central_layer.planning.safety``). Whatever the method returns, the
command that goes out is checked: from the bed's pose and last input, braking at the rate limit after
the hold (T_s + reaction time) must stop the footprint before it reaches any person's predicted disc
(CVTR, position std, growth, margin); else the command is slowed (a convex combination of it and
braking at the rate limit), or the bed brakes at the rate limit. The MPC's plan is kept (next step's
warm start); only the first move changes. Mode "constraint" instead adds the current stopping distance
to the MPC's (soft) human clearance; measured on replayed crowds it does not prevent contacts (see
README). ``Planner(..., safety=None)`` (the default) plans without either.

Pure core: time is an argument; the only clock read is ``perf_counter`` to report
the planner's own compute time (``solve_ms``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from central_layer.planning.mpc import SocialMPC
from central_layer.planning.prediction import predict_cvtr
from central_layer.planning.ps_field import PersonalSpaceField, SymmetricField
from central_layer.planning.recovery import WedgeRecovery, wedged
from central_layer.planning.reference import Route
from central_layer.planning.safety import BrakingSafetyFilter, SafetyDecision
from central_layer.planning.sfm import SocialForcePlanner
from schemas import kinematics as kin
from schemas.config.planning import BaselinesConfig, MPCConfig, PSFieldConfig, RobotConfig
from schemas.config.safety import SafetyConfig
from schemas.config.world import HallwayConfig
from schemas.geometry import HallwayGeometry, rect_point_distance

METHODS = ("proposed", "mpc_pf", "sfm")
# A wedged bed waits at most this many recovery.stuck_time_s for people near it before backing out.
_HUMAN_WAIT = 3.0
# Done at the goal also needs route progress within this [m] of the route's end (within
# goal_tolerance_m of the end point early on, e.g. a route that comes back past its end, is not done).
_GOAL_PROGRESS_M = 1.0
# A human position standard deviation that is not finite counts as this [m] (badly known).
_UNKNOWN_STD_M = 1.0


class PlannerInputError(ValueError):
    """An argument of ``Planner.step``/``set_route`` has the wrong shape or is not finite."""


@dataclass
class PlanResult:
    """u0 ``(4,)``, u_seq ``(N_c, 4)``, x_pred ``(N_p + 1, 3)``; status is OSQP's status for the MPC
    methods ("solved", "recovery:solved" while backing out of a wedge, or "fallback_shifted"/"fallback_stop"
    with the failed status after a colon),
    "sfm" for the SFM, "done" at the goal, "no_route" before set_route; solve_ms = compute time of step()."""

    u0: np.ndarray
    u_seq: np.ndarray
    x_pred: np.ndarray
    status: str
    solve_ms: float
    done: bool
    safety: str = "off"      # the braking-safe filter's reason ("clear", "slowed", "brake") or "off"


class Planner:
    """One planner per robot (see module docstring). ``method`` in ``METHODS``."""

    def __init__(self, robot: RobotConfig, mpc: MPCConfig, ps: PSFieldConfig, baselines: BaselinesConfig,
                 hallway: HallwayConfig | HallwayGeometry, method: str = "proposed",
                 safety: SafetyConfig | None = None):
        if method not in METHODS:
            raise ValueError(f"unknown planner method {method!r}; choose one of {', '.join(METHODS)}")
        self.robot, self.mpc_cfg, self.ps_cfg, self.baselines, self.method = robot, mpc, ps, baselines, method
        self.hallway = hallway if isinstance(hallway, HallwayGeometry) else HallwayGeometry.from_config(hallway)
        self.u_max = np.array([robot.v_max, robot.v_max, robot.steer_max, robot.steer_max])
        self.du = np.array(robot.rate_bounds_per_step(mpc.t_s))
        self.mpc: SocialMPC | None = None
        self.sfm: SocialForcePlanner | None = None
        if method == "proposed":
            self.mpc = SocialMPC(robot, mpc, PersonalSpaceField(ps.s_xx, ps.s_yy, ps.k), self.hallway, mpc.ps_weight)
        elif method == "mpc_pf":
            pf = baselines.pf
            self.mpc = SocialMPC(robot, mpc, SymmetricField(pf.sigma_m), self.hallway, pf.weight)
        else:
            self.sfm = SocialForcePlanner(robot, mpc, baselines.sfm, self.hallway)
        self.route: Route | None = None
        self.s = 0.0
        self._plan: np.ndarray | None = None     # last accepted u_seq (N_c, 4)
        self._fails = 0
        self.recovery = WedgeRecovery(mpc.recovery)
        self.last_timings: dict = {}
        # passive safety (central_layer.planning.safety): the filter after the planner and/or the
        # braking distance in the MPC's human clearance ([safety] mode)
        self.safety_cfg = safety
        on = safety is not None and safety.enabled
        self.safety = BrakingSafetyFilter(robot, mpc.t_s, safety) if on and safety.mode != "constraint" else None
        self._brake_clearance = on and safety.mode != "filter" and self.mpc is not None
        self._braking = BrakingSafetyFilter(robot, mpc.t_s, safety) if self._brake_clearance else None
        self._ctx: tuple | None = None
        self.last_safety: SafetyDecision | None = None

    # ------------------------------------------------------------------
    def set_route(self, route) -> None:
        """Route object or waypoints ``(W, 2)`` (e.g. [start, goal 1, goal 2]); resets progress."""
        if isinstance(route, Route):
            self.route = route
        else:
            wp = np.asarray(route, dtype=float)
            if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) < 2 or not np.isfinite(wp).all():
                raise PlannerInputError(f"waypoints must be a finite (W>=2, 2) array, got shape {wp.shape}")
            c = self.mpc_cfg
            self.route = Route.from_waypoints(wp, turn_radius=c.turn_radius_m, v_ref=min(c.v_ref, self.robot.v_max),
                                              accel=c.ref_accel, yaw_rate_cap=c.ref_yaw_rate, v_start=c.v_ref_min,
                                              axles=(self.robot.l_f, self.robot.l_r),
                                              steer_rate=self.robot.rate_bounds_per_second(c.t_s)[2],
                                              lane_offset=c.lane_offset_m)
        self.s = 0.0
        self._plan = None
        self._fails = 0
        self.recovery.reset()

    def step(self, t: float, robot_pose, robot_input, humans, humans_std=None) -> PlanResult:
        """Plan at time ``t`` [s] from ``robot_pose (3,)`` [X, Y, psi], the last applied input
        ``robot_input (4,)`` and humans ``(H, 5)`` [x, y, yaw, v, omega] (H may be 0) with their
        position standard deviation ``humans_std (H,)`` [m] (None: 0; used by the safety filter)."""
        t0 = time.perf_counter()
        pose, u_prev, h, std = self._checked_inputs(t, robot_pose, robot_input, humans, humans_std)
        self._ctx = (u_prev, h, std)
        if self._brake_clearance:
            self.mpc.extra_clearance_m = self._braking.stopping_distance(float(np.max(np.abs(u_prev[:2]))))
        Nc = self.mpc_cfg.n_c
        if self.route is None:
            u = self._stop_input(u_prev)
            return self._result(u, np.repeat(u[None], Nc, 0), pose, "no_route", t0, False)
        self.s = self.route.project(pose[:2], self.s)
        near = np.linalg.norm(h[:, :2] - pose[:2], axis=1) <= self.mpc_cfg.human_range_m
        h = h[near]
        at_goal = (np.linalg.norm(pose[:2] - self.route.end) <= self.mpc_cfg.goal_tolerance_m
                   and self.s >= self.route.length - _GOAL_PROGRESS_M)
        if at_goal:
            u = self._stop_input(u_prev)
            self._plan = None
            return self._result(u, np.repeat(u[None], Nc, 0), pose, "done", t0, True)
        if self.sfm is not None:
            target, _, _ = self.route.at(self.s + self.baselines.sfm.lookahead_m)
            _, _, v0 = self.route.at(self.s)
            v0 = max(float(v0), self.mpc_cfg.v_ref_min)
            u = self.sfm.command(pose, u_prev, target, v0, h)
            return self._result(u, np.repeat(u[None], Nc, 0), pose, "sfm", t0, False)
        u_seq, status = self._mpc_step(t, pose, u_prev, h)
        return self._result(u_seq[0], u_seq, pose, status, t0, False)

    def _checked_inputs(self, t, robot_pose, robot_input, humans, humans_std):
        """(pose ``(3,)``, u_prev ``(4,)`` clipped to the box, humans ``(H, 5)``, std ``(H,)`` or None,
        non-finite std read as _UNKNOWN_STD_M); PlannerInputError on a bad shape or value."""
        pose = _finite(robot_pose, (3,), "robot_pose")
        u_prev = np.clip(_finite(robot_input, (4,), "robot_input"), -self.u_max, self.u_max)
        h = np.asarray(humans, dtype=float).reshape(-1, 5) if np.size(humans) else np.zeros((0, 5))
        if not np.isfinite(h).all():
            raise PlannerInputError("humans must be finite (H, 5) [x, y, yaw, v, omega]")
        if not np.isfinite(t):
            raise PlannerInputError(f"t must be finite, got {t}")
        std = None if humans_std is None else np.nan_to_num(np.asarray(humans_std, float).reshape(-1),
                                                             nan=_UNKNOWN_STD_M, posinf=_UNKNOWN_STD_M)
        if std is not None and len(std) != len(h):
            raise PlannerInputError(f"humans_std must have one value per human ({len(h)}), got {len(std)}")
        return pose, u_prev, h, std

    def _mpc_step(self, t: float, pose: np.ndarray, u_prev: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, str]:
        """One MPC step towards the route (or backing out of a wedge): (u_seq ``(N_c, 4)``, status)."""
        Np, t_s, rc = self.mpc_cfg.n_p, self.mpc_cfg.t_s, self.mpc_cfg.recovery
        recovering = self.recovery.update(t, self.s, self._wedged(t, pose, h))
        if recovering:
            ref, v_ref, steer_ref = self.recovery.horizon(self.route, self.s, Np, t_s)
        else:
            ref, v_ref, steer_ref = self.route.horizon(self.s, Np, t_s, self.recovery.speed_cap(self.s))
        hp = predict_cvtr(h, Np, t_s)
        guess = None if self._plan is None else np.vstack([self._plan[1:], self._plan[-1:]])
        reverse = rc.speed if recovering else None
        # no reversing away from people (module docstring): anybody near the footprint now or predicted
        forward_only = (not recovering and self.mpc_cfg.allow_reverse and len(h) > 0
                        and _nearest_clearance(pose, self.robot, np.concatenate([h[:, :2], hp[..., :2].reshape(-1, 2)]))
                        <= rc.human_clear_m)
        u_lo = self.mpc.input_lower_bound(reverse, forward_only)
        sol = self.mpc.solve(pose, u_prev, ref, v_ref, hp, guess, steer_ref=steer_ref, reverse_speed=reverse,
                             forward_only=forward_only)
        self.last_timings = sol.timings_ms
        if sol.solved:
            return self._accept(sol.u_seq, u_prev, u_lo), f"recovery:{sol.status}" if recovering else sol.status
        return self._fallback(u_prev, sol.status)

    def _wedged(self, t: float, pose: np.ndarray, h: np.ndarray) -> bool:
        """Wedged: stalled, nobody within recovery.human_clear_m (people passing close are a reason to
        stand, not a wedge; for _HUMAN_WAIT stuck times at most) and the heading into a near wall."""
        rc = self.mpc_cfg.recovery
        stalled = self.recovery.stalled_for(t)
        return (stalled >= rc.stuck_time_s
                and (stalled >= _HUMAN_WAIT * rc.stuck_time_s
                     or _nearest_clearance(pose, self.robot, h[:, :2]) > rc.human_clear_m)
                and wedged(self.hallway, pose, self.robot.length_m, self.robot.width_m, rc.wall_dist_m))

    def _accept(self, u_seq: np.ndarray, u_prev: np.ndarray, u_lo: np.ndarray) -> np.ndarray:
        """The solved moves projected onto the bounds exactly (OSQP meets constraints to its tolerance,
        1e-3); a lower bound above the last input (e.g. forward_only while backing) is approached at the
        rate bound. Becomes the plan."""
        u_seq = u_seq.copy()
        prev = u_prev
        for j in range(len(u_seq)):
            lo = np.minimum(u_lo, prev + self.du)
            u_seq[j] = np.clip(np.clip(u_seq[j], prev - self.du, prev + self.du), lo, self.u_max)
            prev = u_seq[j]
        self._plan = u_seq
        self._fails = 0
        return u_seq

    def _fallback(self, u_prev: np.ndarray, failed: str) -> tuple[np.ndarray, str]:
        """After a failed solve: the shifted previous plan for up to ``mpc.fallback_steps`` steps, then a
        controlled stop; the first move kept within the rate bounds of the last input."""
        self._fails += 1
        if self._plan is not None and self._fails <= self.mpc_cfg.fallback_steps:
            u_seq = np.vstack([self._plan[1:], self._plan[-1:]])
            self._plan = u_seq
            status = f"fallback_shifted:{failed}"
        else:
            u = self._stop_input(u_prev)
            u_seq = np.repeat(u[None], self.mpc_cfg.n_c, 0)
            self._plan = None
            status = f"fallback_stop:{failed}"
        # the shifted plan was feasible one step ago; keep its first move within the rate bounds
        u_seq = u_seq.copy()
        u_seq[0] = np.clip(u_seq[0], u_prev - self.du, u_prev + self.du)
        return u_seq, status

    # ------------------------------------------------------------------
    def _stop_input(self, u_prev: np.ndarray) -> np.ndarray:
        """Controlled stop: both wheel speeds scaled down by the same factor (so |h| only shrinks)
        as fast as the rate bound allows, steering held."""
        vmax = float(np.max(np.abs(u_prev[:2])))
        a = 0.0 if vmax <= self.du[0] else 1.0 - min(self.du[0], self.du[1]) / vmax
        u = u_prev.copy()
        u[:2] *= a
        return u

    def _result(self, u0, u_seq, pose, status, t0, done) -> PlanResult:
        safety = "off"
        if self.safety is not None and not done and self._ctx is not None:
            u_prev, h, std = self._ctx
            dec = self.safety.check(pose, u_prev, u0, h, std)
            self.last_safety = dec
            safety = dec.reason
            if dec.reason != "clear":
                u0 = dec.u
                u_seq = np.array(u_seq, float)
                u_seq[0] = u0
        x_pred = kin.rollout(pose, np.asarray(u_seq)[np.minimum(np.arange(self.mpc_cfg.n_p), self.mpc_cfg.n_c - 1)],
                             self.robot.l_f, self.robot.l_r, self.mpc_cfg.t_s)
        return PlanResult(u0=np.asarray(u0, float).copy(), u_seq=np.asarray(u_seq, float).copy(), x_pred=x_pred,
                          status=status, solve_ms=1e3 * (time.perf_counter() - t0), done=done, safety=safety)


def _nearest_clearance(pose: np.ndarray, robot: RobotConfig, xy: np.ndarray) -> float:
    """Smallest border-to-border distance [m] footprint -> human disc for humans ``xy (H, 2)`` (inf if none)."""
    if not len(xy):
        return float("inf")
    return float(rect_point_distance(pose, robot.length_m, robot.width_m, xy).min() - robot.human_radius_m)


def _finite(a, shape, name) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.shape != shape or not np.isfinite(arr).all():
        raise PlannerInputError(f"{name} must be a finite array of shape {shape}, got shape {arr.shape}")
    return arr
