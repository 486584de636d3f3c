"""The MPC's compiled QP-build kernels (their equality to the numpy specification:
tests/test_kernel_specs.py); the real-time OSQP budget."""

from __future__ import annotations

import numpy as np
import pytest

from central_layer.planning import qp_kernel
from central_layer.planning.mpc import HUMAN_ACTIVE_RANGE_M, INF, SocialMPC
from central_layer.planning.prediction import predict_cvtr
from central_layer.planning.ps_field import PersonalSpaceField, SymmetricField
from central_layer.planning.reference import Route
from schemas.config.planning import MPCConfig, OSQPSettings, PSFieldConfig, RobotConfig
from schemas.config.world import HallwayConfig
from schemas.geometry import HallwayGeometry, footprint_border_points
from tests.reference import qp_kernel_spec as spec


@pytest.mark.parametrize("field", [PersonalSpaceField(1.0, 0.5, 4.0), SymmetricField(0.9)], ids=["ps", "symmetric"])
def test_field_kernel_skips_only_far_humans(field):
    """Humans beyond the cutoff from the whole horizon are left out of J1 (the kernel equals its
    spec, which leaves them out too: tests/test_kernel_specs.py); what they would add is below the
    cutoff's ~1e-3 of the weight."""
    rng = np.random.default_rng(1)
    body = footprint_border_points(2.6, 1.0, 0.4)
    kind, params = spec.field_kind(field)
    cutoff, skipped = 5.0, 0
    for _ in range(10):
        K, H = 20, int(rng.integers(1, 12))
        xs = np.column_stack([np.cumsum(rng.uniform(0, 0.08, K)), rng.normal(0, 0.1, K), rng.normal(0, 0.2, K)])
        humans = np.column_stack([rng.uniform(-3, 12, H), rng.uniform(-2, 2, H), rng.uniform(-np.pi, np.pi, H),
                                  rng.uniform(0, 1.2, H), rng.normal(0, 0.2, H)])
        hp = predict_cvtr(humans, K, 0.1)
        grad, hess = np.empty((K, 3)), np.empty((K, 3, 3))
        qp_kernel.field_gauss_newton(xs, body, hp, kind, params, 15.0, cutoff, grad, hess)
        near = np.min(np.linalg.norm(hp[..., :2] - xs[:, None, :2], axis=-1), axis=0) <= cutoff
        if not near.all():
            skipped += 1
            pts, jac = spec.footprint_jacobian(xs, body)
            _, g_all, _ = spec.convexified_cost(field, pts, jac, hp, 15.0)
            assert np.abs(g_all - grad).max() < 1e-3 * 15.0
    assert skipped


def test_clearance_rows_constrain_near_people_only():
    """Near people get a row, people beyond the active range do not (the rows equal their spec:
    tests/test_kernel_specs.py)."""
    rng = np.random.default_rng(2)
    ha, hw, need = 1.3, 0.5, 0.4
    for H, Hc in ((3, 8), (8, 8), (14, 8), (5, 2)):
        K = 20
        xs = np.column_stack([rng.uniform(0, 3, K), rng.normal(0, 0.2, K), rng.uniform(-np.pi, np.pi, K)])
        hp = np.concatenate([xs[:, None, :2] + rng.uniform(-7, 7, (K, H, 2)), np.zeros((K, H, 1))], -1)
        hp[:, 0, :2] = xs[:, :2] + 0.2 * rng.normal(size=(K, 2))  # one person inside the footprint
        vals, ub = np.empty((K, Hc, 3)), np.empty((K, Hc))
        qp_kernel.human_clearance_rows(xs, np.ascontiguousarray(hp), ha, hw, need, HUMAN_ACTIVE_RANGE_M, INF, vals, ub)
        assert (ub < INF).any() and (ub[:, :min(H, Hc)] == INF).any()


def _tight_case(max_iter):
    """A squeezed 8-person step (the bed between a wall and people walking at it)."""
    robot, ps = RobotConfig(), PSFieldConfig()
    cfg = MPCConfig(osqp=OSQPSettings(max_iter=max_iter))
    geom = HallwayGeometry.from_config(HallwayConfig())
    mpc = SocialMPC(robot, cfg, PersonalSpaceField(ps.s_xx, ps.s_yy, ps.k), geom, cfg.ps_weight)
    route = Route.from_waypoints([[1.5, 0], [14.25, 0], [14.25, 8.5]], turn_radius=2.5, v_ref=0.55, accel=0.25,
                                 yaw_rate_cap=0.2, v_start=0.1)
    rng = np.random.default_rng(3)
    humans = np.column_stack([rng.uniform(4.5, 7, 8), rng.uniform(-1.4, 1.4, 8), np.pi + rng.normal(0, 0.3, 8),
                              rng.uniform(0.8, 1.2, 8), np.zeros(8)])
    ref, v, st = route.horizon(1.5, cfg.n_p, cfg.t_s)
    hp = predict_cvtr(humans, cfg.n_p, cfg.t_s)
    args = (np.array([3.0, 0.4, 0.1]), np.array([0.5, 0.5, 0.05, -0.05]), ref, v, hp)
    return mpc, args, st


def test_budget_spent_iterate_seeds_the_next_step_and_is_used_only_if_nearly_feasible():
    full, args, st = _tight_case(100000)
    converged = full.solve(*args, steer_ref=st)
    assert converged.solved and converged.status == "solved"
    needed = converged.iterations
    budget = max(10, needed // 4)
    assert needed > 2 * budget
    mpc, args, st = _tight_case(budget)
    spent = 0
    for step in range(12):  # the same QP again and again: each step continues from the last dual
        sol = mpc.solve(*args, steer_ref=st)
        spent += sol.iterations
        if sol.status == "solved":
            break
        if sol.solved:  # a spent budget's iterate is used only within accept_prim_res
            assert mpc.solver.solve(raise_error=False).info.prim_res <= 10 * mpc.cfg.osqp.accept_prim_res
    assert sol.status == "solved" and step >= 1
    np.testing.assert_allclose(sol.u_seq, converged.u_seq, atol=0.02)
