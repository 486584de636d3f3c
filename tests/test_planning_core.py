"""Planning cores: kinematics, PS field, prediction, reference, QP convexity, metrics."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from central_layer.planning.metrics import clearance_series, collision_count, path_irregularity, run_metrics
from central_layer.planning.mpc import SocialMPC
from central_layer.planning.prediction import predict_cvtr
from central_layer.planning.ps_field import PersonalSpaceField, SymmetricField
from central_layer.planning.reference import Route
from schemas import kinematics as kin
from schemas.config.planning import MPCConfig, OSQPSettings, PSFieldConfig, RobotConfig
from schemas.config.world import HallwayConfig
from schemas.geometry import HallwayGeometry, rect_point_distance
from tests.reference import qp_kernel_spec as qp_spec

L_F = L_R = 1.2


def _random_states(rng, n):
    x = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    u = np.column_stack([rng.uniform(-0.7, 0.7, (n, 2)), rng.uniform(-1.2, 1.2, (n, 2))])
    return x, u


def test_paper_model_matches_rigid_body_velocity_without_slip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        vx, vy, om = rng.uniform(0.1, 0.6), rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.3)
        u = kin.inverse_body_velocity(vx, vy, om, L_F, L_R)
        assert abs(kin.no_slip_residual(u)) < 1e-12
        f = kin.derivatives(np.zeros(3), u, L_F, L_R)
        np.testing.assert_allclose(f, [vx, vy, om], atol=1e-9)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(1)
    x, u = _random_states(rng, 40)
    _, A, B = qp_spec.linearise(x, u, L_F, L_R, 0.1)
    e = 1e-6
    for i in range(4):
        du = np.zeros(4)
        du[i] = e
        fd = (kin.step(x, u + du, L_F, L_R, 0.1) - kin.step(x, u - du, L_F, L_R, 0.1)) / (2 * e)
        np.testing.assert_allclose(B[..., i], fd, atol=1e-6)
    for i in range(3):
        dx = np.zeros(3)
        dx[i] = e
        fd = (kin.step(x + dx, u, L_F, L_R, 0.1) - kin.step(x - dx, u, L_F, L_R, 0.1)) / (2 * e)
        np.testing.assert_allclose(A[..., i], fd, atol=1e-6)


def test_linearised_model_matches_nonlinear_for_small_steps():
    rng = np.random.default_rng(2)
    x, u = _random_states(rng, 50)
    x_next, A, B = qp_spec.linearise(x, u, L_F, L_R, 0.1)
    for scale in (1e-2, 1e-3):
        dx = rng.normal(0, scale, x.shape)
        du = rng.normal(0, scale, u.shape)
        lin = x_next + np.einsum("nij,nj->ni", A, dx) + np.einsum("nij,nj->ni", B, du)
        true = kin.step(x + dx, u + du, L_F, L_R, 0.1)
        # first-order model: the error is second order in the perturbation
        assert np.abs(lin - true).max() < 5 * scale**2


def test_discrete_step_converges_to_continuous_model():
    x = np.array([0.0, 0.0, 0.3])
    u = np.array([0.6, 0.55, 0.4, -0.3])
    fine = x.copy()
    for _ in range(1000):
        fine = fine + 1e-4 * kin.derivatives(fine, u, L_F, L_R)
    coarse = kin.step(x, u, L_F, L_R, 0.1)
    assert np.abs(coarse - fine).max() < 1e-4


def test_rollout_equals_repeated_step():
    rng = np.random.default_rng(3)
    _, u = _random_states(rng, 15)
    x = np.array([1.0, -2.0, 0.5])
    xs = [x]
    for k in range(15):
        xs.append(kin.step(xs[-1], u[k], L_F, L_R, 0.1))
    np.testing.assert_allclose(kin.rollout(x, u, L_F, L_R, 0.1), np.array(xs), atol=1e-12)


def _reach(field, direction, level=0.5):
    """Distance from the person along ``direction`` (person frame, person at 0 facing +x) where Omega = level."""
    r = np.linspace(0.0, 6.0, 60001)
    pts = (r[:, None] * np.asarray(direction, float)[None, :])[None]
    val, _ = field.value_grad(pts, np.zeros((1, 1, 3)))
    return r[np.argmax(val[0, 0] < level)]


def test_ps_field_is_twice_as_long_in_front_as_behind_and_sideways():
    ps = PSFieldConfig()
    f = PersonalSpaceField(ps.s_xx, ps.s_yy, ps.k)
    front, back = _reach(f, [1, 0]), _reach(f, [-1, 0])
    left, right = _reach(f, [0, 1]), _reach(f, [0, -1])
    assert front == pytest.approx(2 * back, rel=0.03)
    assert front == pytest.approx(2 * left, rel=0.03)
    assert left == pytest.approx(right, rel=1e-3)
    sym = SymmetricField(1.0)
    assert _reach(sym, [1, 0]) == pytest.approx(_reach(sym, [-1, 0]), rel=1e-3)


def test_ps_field_rotates_with_the_person_and_gradient_matches_fd():
    f = PersonalSpaceField(1.2, 0.6, 4.0)
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(3, 7, 2))
    hum = np.concatenate([rng.normal(size=(3, 2, 2)), rng.uniform(-3, 3, (3, 2, 1))], -1)
    val, grad = f.value_grad(pts, hum)
    e = 1e-6
    for i in range(2):
        d = np.zeros(2)
        d[i] = e
        fd = (f.value_grad(pts + d, hum)[0] - f.value_grad(pts - d, hum)[0]) / (2 * e)
        np.testing.assert_allclose(grad[..., i], fd, atol=1e-7)
    # a person facing +y has the long lobe along +y
    face_y = np.array([[[0.0, 0.0, np.pi / 2]]])
    v_front, _ = f.value_grad(np.array([[[0.0, 1.0]]]), face_y)
    v_side, _ = f.value_grad(np.array([[[1.0, 0.0]]]), face_y)
    assert v_front[0, 0, 0] > v_side[0, 0, 0]


def test_convexified_hessian_is_psd():
    rng = np.random.default_rng(5)
    f = PersonalSpaceField(1.2, 0.6, 4.0)
    pts = rng.normal(size=(20, 18, 2))
    jac = rng.normal(size=(20, 18, 2, 3))
    hum = np.concatenate([rng.normal(size=(20, 6, 2)), rng.uniform(-3, 3, (20, 6, 1))], -1)
    _, _, H = qp_spec.convexified_cost(f, pts, jac, hum, 30.0)
    assert np.linalg.eigvalsh(H).min() > -1e-9


def test_cvtr_prediction_straight_and_turning():
    h = np.array([[0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.5]])
    p = predict_cvtr(h, 20, 0.1)
    np.testing.assert_allclose(p[-1, 0], [2.0, 0.0, 0.0], atol=1e-12)
    # turning: stays on the circle of radius v / omega = 2 around (0, 2)
    np.testing.assert_allclose(np.linalg.norm(p[:, 1, :2] - [0.0, 2.0], axis=1), 2.0, atol=1e-9)
    np.testing.assert_allclose(p[-1, 1, 2], 1.0, atol=1e-12)


def test_route_straight_then_turn_with_speed_profile():
    r = Route.from_waypoints([[1.5, 0.0], [14.25, 0.0], [14.25, 8.5]], turn_radius=2.5, v_ref=0.55, accel=0.25,
                             yaw_rate_cap=0.2, v_start=0.1)
    np.testing.assert_allclose(r.xy[0], [1.5, 0.0])
    np.testing.assert_allclose(r.end, [14.25, 8.5])
    assert r.psi[-1] == pytest.approx(np.pi / 2)
    assert r.v.max() <= 0.55 + 1e-12
    turning = np.abs(r.kappa) > 0
    assert r.v[turning].max() <= 0.2 * 2.5 + 1e-9
    ref, v, _ = r.horizon(0.0, 20, 0.1)
    assert (np.diff(ref[:, 0]) > 0).all()
    with pytest.raises(ValueError):
        Route.from_waypoints([[0.0, 0.0]], turn_radius=1, v_ref=1, accel=1, yaw_rate_cap=1, v_start=0.1)


def test_qp_is_convex_and_matches_data_layout():
    # a cold start needs more than the real-time budget (test_planning_qp_kernel covers that): solve it out
    robot, cfg, ps = RobotConfig(), MPCConfig(osqp=OSQPSettings(max_iter=20000)), PSFieldConfig()
    geom = HallwayGeometry.from_config(HallwayConfig())
    mpc = SocialMPC(robot, cfg, PersonalSpaceField(ps.s_xx, ps.s_yy, ps.k), geom, cfg.ps_weight)
    route = Route.from_waypoints([[1.5, 0], [14.25, 0], [14.25, 8.5]], turn_radius=2.5, v_ref=0.55, accel=0.25,
                                 yaw_rate_cap=0.2, v_start=0.1)
    rng = np.random.default_rng(6)
    humans = np.column_stack([rng.uniform(3, 8, 6), rng.uniform(-1.5, 1.5, 6), rng.uniform(-3, 3, 6),
                              rng.uniform(0.5, 1.2, 6), np.zeros(6)])
    ref, v, st = route.horizon(2.0, cfg.n_p, cfg.t_s)
    sol = mpc.solve(np.array([3.5, 0.1, 0.05]), np.array([0.4, 0.4, 0.0, 0.0]), ref, v,
                    predict_cvtr(humans, cfg.n_p, cfg.t_s), steer_ref=st)
    assert sol.solved
    P, q, A, l, u = mpc.qp_matrices()
    Pf = sp.triu(P).toarray()
    Pf = Pf + Pf.T - np.diag(np.diag(Pf))
    assert np.linalg.eigvalsh(Pf).min() > -1e-8
    assert (l <= u).all()
    # the solution satisfies the constraints of the QP it solved (to solver tolerance)
    z = mpc.solver.solve(raise_error=False).x
    Az = A @ z
    assert (Az >= l - 1e-2).all() and (Az <= u + 1e-2).all()


def test_rectangle_distance_and_metrics_on_hand_made_geometry():
    pose = np.array([0.0, 0.0, 0.0])
    pts = np.array([[2.3, 0.0], [0.0, 1.5], [2.3, 1.5], [0.0, 0.0]])
    d = rect_point_distance(pose, 2.6, 1.0, pts)
    np.testing.assert_allclose(d, [1.0, 1.0, np.hypot(1.0, 1.0), -0.5])
    rotated = rect_point_distance(np.array([0.0, 0.0, np.pi / 2]), 2.6, 1.0, np.array([[0.0, 2.3]]))
    np.testing.assert_allclose(rotated, [1.0])
    # a robot driving along x past a person standing 1.5 m to the side, then a collision
    t = np.arange(0, 10.01, 0.1)
    robot = np.column_stack([0.5 * t, np.zeros_like(t), np.zeros_like(t)])
    humans = np.full((len(t), 2, 3), np.nan)
    humans[:, 0] = [2.5, 1.5, 0.0]
    humans[40:60, 1] = [3.0, 0.2, 0.0]        # present for 2 s, inside the rectangle part of the time
    c = clearance_series(robot, humans, 2.6, 1.0, 0.25)
    assert np.nanmin(c[:, 0]) == pytest.approx(1.5 - 0.5 - 0.25)
    assert np.isinf(c[:39, 1]).all()
    assert collision_count(c) == 1
    m = run_metrics(t, robot, humans, 2.6, 1.0, 0.25, reached=True)
    assert m.collisions == 1 and not m.success
    assert m.clearance_m < 0
    assert m.distance_m == pytest.approx(5.0)
    assert m.time_s == pytest.approx(10.0)
    assert m.intimate_time_s > 0 and m.personal_time_s >= m.intimate_time_s
    assert m.min_ttc_s == 0.0
    assert path_irregularity(robot) == pytest.approx(0.0, abs=1e-9)
    zig = np.column_stack([np.arange(0, 10, 0.5), 0.3 * (np.arange(20) % 2), np.zeros(20)])
    assert path_irregularity(zig) > 0.5
