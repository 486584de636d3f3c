"""The MPC's compiled QP-build kernels equal their numpy references; the real-time OSQP budget."""

from __future__ import annotations

import numpy as np
import pytest

from schemas import kinematics as kin
from central_layer.planning import qp_kernel
from schemas.geometry import HallwayGeometry, footprint_border_points
from central_layer.planning.mpc import HUMAN_ACTIVE_RANGE_M, INF, SocialMPC, human_clearance_rows_reference
from central_layer.planning.prediction import predict_cvtr
from central_layer.planning.ps_field import PersonalSpaceField, SymmetricField, convexified_cost
from central_layer.planning.reference import Route
from schemas.config.planning import MPCConfig, OSQPSettings, PSFieldConfig, RobotConfig
from schemas.config.world import HallwayConfig

L_F = L_R = 1.2


def test_linearised_rollout_equals_numpy_rollout_and_jacobians():
    rng = np.random.default_rng(0)
    for _ in range(20):
        x0 = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
        u = np.column_stack([rng.uniform(-0.7, 0.7, (20, 2)), rng.uniform(-1.6, 1.6, (20, 2))])  # past +-pi/2: clipped
        xbar, A, B = np.empty((21, 3)), np.empty((20, 3, 3)), np.empty((20, 3, 4))
        qp_kernel.linearised_rollout(x0, u, L_F, L_R, 0.1, kin.STEER_EPS, xbar, A, B)
        ref = kin.rollout(x0, u, L_F, L_R, 0.1)
        _, A_ref, B_ref = kin.linearise(ref[:-1], u, L_F, L_R, 0.1)
        np.testing.assert_allclose(xbar, ref, rtol=0, atol=1e-11)
        np.testing.assert_allclose(A, A_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(B, B_ref, rtol=1e-9, atol=1e-9)


def _footprint_jacobian(xs, body):
    c, s = np.cos(xs[:, 2])[:, None], np.sin(xs[:, 2])[:, None]
    bx, by = body[:, 0], body[:, 1]
    pts = np.stack([xs[:, 0:1] + c * bx - s * by, xs[:, 1:2] + s * bx + c * by], -1)
    jac = np.zeros(pts.shape[:2] + (2, 3))
    jac[..., 0, 0] = jac[..., 1, 1] = 1.0
    jac[..., 0, 2] = -(s * bx + c * by)
    jac[..., 1, 2] = c * bx - s * by
    return pts, jac


@pytest.mark.parametrize("field", [PersonalSpaceField(1.0, 0.5, 4.0), SymmetricField(0.9)], ids=["ps", "symmetric"])
def test_field_kernel_equals_convexified_cost_and_skips_only_far_humans(field):
    rng = np.random.default_rng(1)
    body = footprint_border_points(2.6, 1.0, 0.4)
    if isinstance(field, PersonalSpaceField):
        kind, params = qp_kernel.FIELD_ASYMMETRIC, np.array([field.s_xx, field.s_yy, field.k])
    else:
        kind, params = qp_kernel.FIELD_SYMMETRIC, np.array([field.sigma, 0.0, 0.0])
    cutoff = 5.0
    for _ in range(10):
        K, H = 20, int(rng.integers(1, 12))
        xs = np.column_stack([np.cumsum(rng.uniform(0, 0.08, K)), rng.normal(0, 0.1, K), rng.normal(0, 0.2, K)])
        humans = np.column_stack([rng.uniform(-3, 12, H), rng.uniform(-2, 2, H), rng.uniform(-np.pi, np.pi, H),
                                  rng.uniform(0, 1.2, H), rng.normal(0, 0.2, H)])
        hp = predict_cvtr(humans, K, 0.1)
        grad, hess = np.empty((K, 3)), np.empty((K, 3, 3))
        qp_kernel.field_gauss_newton(xs, body, hp, kind, params, 15.0, cutoff, grad, hess)
        near = np.min(np.linalg.norm(hp[..., :2] - xs[:, None, :2], axis=-1), axis=0) <= cutoff
        pts, jac = _footprint_jacobian(xs, body)
        _, g_ref, H_ref = convexified_cost(field, pts, jac, hp[:, near], 15.0)
        np.testing.assert_allclose(grad, g_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(hess, H_ref, rtol=1e-9, atol=1e-12)
        if not near.all():  # the far humans do contribute something, only below the cutoff's ~1e-3
            _, g_all, _ = convexified_cost(field, pts, jac, hp, 15.0)
            assert np.abs(g_all - grad).max() < 1e-3 * 15.0


def test_clearance_rows_kernel_equals_reference_inside_outside_and_few_humans():
    rng = np.random.default_rng(2)
    ha, hw, need = 1.3, 0.5, 0.4
    for H, Hc in ((0, 8), (3, 8), (8, 8), (14, 8), (5, 2)):
        K = 20
        xs = np.column_stack([rng.uniform(0, 3, K), rng.normal(0, 0.2, K), rng.uniform(-np.pi, np.pi, K)])
        hp = np.concatenate([xs[:, None, :2] + rng.uniform(-7, 7, (K, H, 2)), np.zeros((K, H, 1))], -1)
        if H:
            hp[:, 0, :2] = xs[:, :2] + 0.2 * rng.normal(size=(K, 2))  # one person inside the footprint
        vals, ub = np.empty((K, Hc, 3)), np.empty((K, Hc))
        qp_kernel.human_clearance_rows(xs, np.ascontiguousarray(hp), ha, hw, need, HUMAN_ACTIVE_RANGE_M, INF, vals, ub)
        v_ref, ub_ref = human_clearance_rows_reference(xs, hp, ha, hw, need, Hc)
        np.testing.assert_allclose(vals, v_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ub, ub_ref, rtol=1e-12, atol=1e-12)
        if H:  # near people constrained, people beyond the active range not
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
