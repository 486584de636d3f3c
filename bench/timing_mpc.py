"""`sapcope bench timing` rows for the MPC: component "mpc_step", cases 2h, 6h, 12h, 24h.

One step = linearise + build + update + solve of the proposed MPC, humans within the
planner's range (scattered around the bed's horizon, walking towards it). Reference
"osqp_solve": the bare warm-started OSQP ``solve()`` of the same QP in the same run.
Cases "<H>h+safety": the same steps plus the braking-safe filter's check of their first move
(``central_layer.planning.safety``, the site default ``[safety]``) in the same run; reference
"mpc_step": the step without it.
"""

from __future__ import annotations

import time

import numpy as np

from central_layer.planning.mpc import SocialMPC
from central_layer.planning.prediction import predict_cvtr
from central_layer.planning.ps_field import PersonalSpaceField
from central_layer.planning.reference import Route
from central_layer.planning.safety import BrakingSafetyFilter
from schemas.config.planning import MPCConfig, PSFieldConfig, RobotConfig
from schemas.config.safety import SafetyConfig
from schemas.config.world import HallwayConfig
from schemas.geometry import HallwayGeometry
from sim.scenarios import GOAL_1, GOAL_2, ROBOT_START

CASES = (2, 6, 12, 24)
SAFETY_CASES = (6, 24)


def _setup():
    robot, cfg, ps = RobotConfig(), MPCConfig(), PSFieldConfig()
    geom = HallwayGeometry.from_config(HallwayConfig())
    mpc = SocialMPC(robot, cfg, PersonalSpaceField(ps.s_xx, ps.s_yy, ps.k), geom, cfg.ps_weight)
    route = Route.from_waypoints(np.stack([ROBOT_START[:2], GOAL_1, GOAL_2]), turn_radius=cfg.turn_radius_m,
                                 v_ref=cfg.v_ref, accel=cfg.ref_accel, yaw_rate_cap=cfg.ref_yaw_rate,
                                 v_start=cfg.v_ref_min, axles=(robot.l_f, robot.l_r),
                                 steer_rate=robot.rate_bounds_per_second(cfg.t_s)[2], lane_offset=cfg.lane_offset_m)
    return robot, cfg, mpc, route


def measure(n_humans: int, steps: int, seed: int = 0) -> dict:
    """Run ``steps`` MPC steps along the straight with ``n_humans`` people ahead; times in ms."""
    robot, cfg, mpc, route = _setup()
    rng = np.random.default_rng(seed)
    x = np.array([3.0, 0.0, 0.0])
    u = np.array([0.5, 0.5, 0.0, 0.0])
    humans = np.column_stack([rng.uniform(4.5, 11.0, n_humans), rng.uniform(-1.4, 1.4, n_humans),
                              np.pi + rng.normal(0, 0.3, n_humans), rng.uniform(0.6, 1.2, n_humans),
                              np.zeros(n_humans)])
    s, guess = 0.0, None
    step_ms, solve_ms, safety_ms = [], [], []
    safety = BrakingSafetyFilter(robot, cfg.t_s, SafetyConfig())
    for k in range(steps):
        s = route.project(x[:2], s)
        ref, v_ref, steer = route.horizon(s, cfg.n_p, cfg.t_s)
        hp = predict_cvtr(humans, cfg.n_p, cfg.t_s)
        t0 = time.perf_counter()
        sol = mpc.solve(x, u, ref, v_ref, hp, guess, steer_ref=steer)
        t1 = time.perf_counter()
        step_ms.append(1e3 * (t1 - t0))
        safety.check(x, u, sol.u_seq[0], humans)
        safety_ms.append(1e3 * (time.perf_counter() - t1))
        # bare solve() of the same QP, from the same warm start as the step's solve
        zw, yw = mpc.last_warm_start
        mpc.solver.warm_start(x=zw, y=yw)
        t2 = time.perf_counter()
        mpc.solver.solve(raise_error=False)
        solve_ms.append(1e3 * (time.perf_counter() - t2))
        u = sol.u_seq[0]
        guess = np.vstack([sol.u_seq[1:], sol.u_seq[-1:]])
        x = sol.x_pred[1]
        # people walk on; those who passed the bed re-enter ahead of it
        humans[:, 0] += cfg.t_s * humans[:, 3] * np.cos(humans[:, 2])
        humans[:, 1] += cfg.t_s * humans[:, 3] * np.sin(humans[:, 2])
        humans[:, 1] = np.clip(humans[:, 1], -1.5, 1.5)
        back = humans[:, 0] < x[0] - 2.0
        humans[back, 0] = x[0] + rng.uniform(5.0, 9.0, back.sum())
        if x[0] > 10.0:
            x = np.array([3.0, rng.uniform(-0.3, 0.3), 0.0])
            s, guess = 0.0, None
    return {"step": np.array(step_ms), "solve": np.array(solve_ms), "safety": np.array(safety_ms)}


def rows(quick: bool = False) -> list[dict]:
    steps = 60 if quick else 400
    out = []
    for h in CASES:
        m = measure(h, steps)
        st, so = m["step"][5:], m["solve"][5:]
        out.append({"component": "mpc_step", "case": f"{h}h", "ms_p50": float(np.percentile(st, 50)),
                    "ms_p99": float(np.percentile(st, 99)), "reference": "osqp_solve",
                    "reference_ms_p50": float(np.percentile(so, 50))})
        if h in SAFETY_CASES:
            ss = st + m["safety"][5:]
            out.append({"component": "mpc_step", "case": f"{h}h+safety", "ms_p50": float(np.percentile(ss, 50)),
                        "ms_p99": float(np.percentile(ss, 99)), "reference": "mpc_step",
                        "reference_ms_p50": float(np.percentile(st, 50))})
    return out


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(rows(quick=False), indent=2))
