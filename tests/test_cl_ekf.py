"""CVTR EKF: analytic Jacobian vs finite differences, the omega -> 0 limit, yaw wrap, IMM basics."""

import numpy as np
import pytest

from central_layer import ekf, imm
from tests.reference import tracking_kernel_spec as tracking_spec


def _fd_jacobian(x, dt, h=1e-6):
    J = np.zeros((5, 5))
    for i in range(5):
        e = np.zeros(5)
        e[i] = h
        d = tracking_spec.cvtr_step(x + e, dt) - tracking_spec.cvtr_step(x - e, dt)
        d[2] = ekf.wrap_angle(d[2])
        J[:, i] = d / (2 * h)
    return J


@pytest.mark.parametrize("omega", [0.0, 1e-9, 1e-5, 0.004, -0.3, 1.7])
@pytest.mark.parametrize("dt", [0.01, 0.1, 0.7])
def test_jacobian_matches_finite_differences(omega, dt):
    rng = np.random.default_rng(int(1000 * abs(omega)) + int(100 * dt))
    for _ in range(5):
        x = np.array([rng.normal(), rng.normal(), rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), omega])
        F = tracking_spec.cvtr_jacobian(x, dt)
        assert np.allclose(F, _fd_jacobian(x, dt), atol=2e-6, rtol=1e-5)


def test_small_turn_series_is_continuous_with_exact_form():
    # on both sides of the series threshold the step is the same smooth function
    for dt in (0.1, 0.5):
        w0 = 1e-3 / dt
        x_lo = np.array([1.0, 2.0, 0.4, 1.3, w0 * (1 - 1e-6)])
        x_hi = np.array([1.0, 2.0, 0.4, 1.3, w0 * (1 + 1e-6)])
        assert np.allclose(tracking_spec.cvtr_step(x_lo, dt), tracking_spec.cvtr_step(x_hi, dt), atol=1e-9)
        assert np.allclose(tracking_spec.cvtr_jacobian(x_lo, dt), tracking_spec.cvtr_jacobian(x_hi, dt), atol=1e-8)


def test_omega_zero_is_straight_line_and_turn_is_a_circle():
    x = np.array([0.0, 0.0, np.pi / 2, 2.0, 0.0])
    assert np.allclose(tracking_spec.cvtr_step(x, 1.5), [0.0, 3.0, np.pi / 2, 2.0, 0.0], atol=1e-12)
    # a quarter circle of radius v / omega = 1 from (0, 0) heading +x, turning left
    x = np.array([0.0, 0.0, 0.0, 1.0, 1.0])
    y = tracking_spec.cvtr_step(x, np.pi / 2)
    assert np.allclose(y[:3], [1.0, 1.0, np.pi / 2], atol=1e-12)


def test_batched_step_equals_single():
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.normal(size=(8, 2)), rng.uniform(-3, 3, 8), rng.normal(size=8), rng.normal(size=8) * 0.5])
    X[0, 4] = 0.0
    dt = rng.uniform(0.01, 0.5, 8)
    out = tracking_spec.cvtr_step(X, dt)
    for k in range(8):
        assert np.allclose(out[k], tracking_spec.cvtr_step(X[k], dt[k]))


def test_wrap_angle_range():
    a = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 7.0, -7.0])
    w = ekf.wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert w[0] == pytest.approx(np.pi) and w[1] == pytest.approx(np.pi)


def test_yaw_update_across_the_wrap():
    # state heading +179 deg, measurement -179 deg: a 2-degree innovation, not 358
    x = np.array([0.0, 0.0, np.radians(179.0), 1.0, 0.0])
    P = np.diag([0.1, 0.1, 0.05, 0.5, 0.5])
    z = np.array([0.0, 0.0, np.radians(-179.0)])
    r = tracking_spec.ekf_update(x, P, z, np.diag([0.01, 0.01, 0.05]))
    assert abs(r.innovation[2]) == pytest.approx(np.radians(2.0), abs=1e-9)
    assert abs(r.x[2]) > np.radians(178.0)  # stays near +-180, never pulled to 0
    assert -np.pi < r.x[2] <= np.pi
    # batched form agrees
    x1, P1, nu, S, nis = tracking_spec.ekf_update_batch(x[None], P[None], z[None], np.diag([0.01, 0.01, 0.05])[None])
    assert np.allclose(x1[0], r.x) and np.allclose(P1[0], r.P)


def test_process_noise_is_additive_in_time():
    # two half steps of pure noise growth (v = 0, omega = 0: F = I) equal one full step
    x = np.array([0.0, 0.0, 0.3, 0.0, 0.0])
    n = ekf.ProcessNoise(0.5, 0.4, 0.1)
    Q1 = tracking_spec.process_noise(x, 0.2, n)
    Q2 = 2 * tracking_spec.process_noise(x, 0.1, n)
    assert np.allclose(np.diag(Q1)[[3, 4]], np.diag(Q2)[[3, 4]])
    assert np.all(np.linalg.eigvalsh(Q1) > -1e-15)


def test_flip_heading_preserves_motion():
    x = np.array([1.0, -2.0, 0.7, -1.1, 0.4])
    P = np.diag([0.1, 0.2, 0.3, 0.4, 0.5])
    x2, P2 = ekf.flip_heading(x, P)
    assert np.allclose(tracking_spec.cvtr_step(x, 0.8)[:2], tracking_spec.cvtr_step(x2, 0.8)[:2])
    assert x2[3] == pytest.approx(1.1)


def test_imm_transition_matrix_and_probabilities():
    from scipy.linalg import expm

    R = np.array([[-0.3, 0.3], [1.0, -1.0]])
    assert np.allclose(tracking_spec.transition_matrix(R, 0.37), expm(R * 0.37))
    # a measurement far off the steady model's prediction shifts probability to the manoeuvre model
    noises = [ekf.ProcessNoise(0.05, 0.05, 0.01), ekf.ProcessNoise(2.0, 2.0, 0.3)]
    xs = np.array([[0.0, 0.0, 0.0, 1.0, 0.0]] * 2)
    Ps = np.array([np.diag([0.01, 0.01, 0.01, 0.01, 0.01])] * 2)
    mu = np.array([0.9, 0.1])
    xs, Ps, c = tracking_spec.predict(xs, Ps, mu, 0.1, noises, R)
    _, _, mu_far, _ = tracking_spec.update(xs, Ps, c, np.array([0.1, 0.5, 0.0]), np.diag([0.01, 0.01, 0.05]))
    _, _, mu_near, _ = tracking_spec.update(xs, Ps, c, np.array([0.1, 0.0, 0.0]), np.diag([0.01, 0.01, 0.05]))
    assert mu_far[1] > c[1] > mu_near[1]
    assert mu_far[1] > 2 * mu_near[1]


def _fd_damped(x, dt, tau, h=1e-6):
    J = np.zeros((5, 5))
    for i in range(5):
        e = np.zeros(5)
        e[i] = h
        d = tracking_spec.damped_step(x + e, dt, tau)[0] - tracking_spec.damped_step(x - e, dt, tau)[0]
        d[2] = ekf.wrap_angle(d[2])
        J[:, i] = d / (2 * h)
    return J


@pytest.mark.parametrize("omega", [0.0, 0.3, -1.2])
@pytest.mark.parametrize("dt", [0.05, 0.4])
def test_damped_step_jacobian_and_limits(omega, dt):
    x = np.array([1.0, -0.5, 0.7, 1.3, omega])
    tau = 0.3
    x1, F = tracking_spec.damped_step(x, dt, tau)
    assert np.allclose(F, _fd_damped(x, dt, tau), atol=2e-6, rtol=1e-5)
    g = np.exp(-dt / tau)
    assert x1[3] == pytest.approx(1.3 * g) and x1[4] == pytest.approx(omega * g)
    # the same arc as CVTR, run for the arc length v tau (1 - g) instead of v dt
    assert np.allclose(x1[:3], tracking_spec.cvtr_step(x, tau * (1 - g))[:3])
    # total distance ever travelled is v tau: a stopping person does not run on
    far = tracking_spec.damped_step(np.array([0.0, 0.0, 0.0, 1.3, 0.0]), 50.0, tau)[0]
    assert far[0] == pytest.approx(1.3 * tau) and abs(far[3]) < 1e-12
    # tau = inf is plain CVTR (also inside a batch mixing both kinds of rows)
    X = np.stack([x, x])
    Xb, Fb = tracking_spec.damped_step(X, dt, np.array([np.inf, tau]))
    assert np.allclose(Xb[0], tracking_spec.cvtr_step(x, dt)) and np.allclose(Fb[0], tracking_spec.cvtr_jacobian(x, dt))
    assert np.allclose(Xb[1], x1) and np.allclose(Fb[1], F)


def test_three_model_transition_matrix_matches_expm():
    from scipy.linalg import expm

    R = np.array([[-0.35, 0.3, 0.05], [1.0, -1.05, 0.05], [0.5, 0.5, -1.0]])
    for T in (0.0, 0.01, 0.1, 0.37, 3.0, 40.0):
        Pi = tracking_spec.transition_matrix(R, T)
        assert np.allclose(Pi, expm(R * T), atol=1e-12)
        assert np.allclose(Pi.sum(axis=1), 1.0)


def test_batched_imm_predict_and_update_equal_the_per_track_forms():
    # the vectorised forms (all K x M models in one EKF call) against the single-track reference
    rng = np.random.default_rng(7)
    noises = [
        ekf.ProcessNoise(0.15, 0.2, 0.02),
        ekf.ProcessNoise(1.5, 2.0, 0.3),
        ekf.ProcessNoise(0.15, 0.2, 0.02, speed_tau_s=0.2),
    ]
    R = np.array([[-0.35, 0.3, 0.05], [1.0, -1.05, 0.05], [0.5, 0.5, -1.0]])
    K, M = 4, 3
    xs = np.column_stack([rng.normal(size=(K * M, 2)), rng.uniform(-3.1, 3.1, K * M), rng.uniform(0, 1.5, K * M),
                          rng.normal(0, 0.3, K * M)]).reshape(K, M, 5)
    xs[0, :, 2] = [3.1, -3.1, 3.05]  # headings across the wrap
    A = rng.normal(size=(K, M, 5, 5)) * 0.1
    Ps = A @ np.swapaxes(A, -1, -2) + 0.01 * np.eye(5)
    mu = rng.dirichlet(np.ones(M), K)
    xb, Pb, cb = imm.predict_batch(xs, Ps, mu, 0.1, noises, R)
    z = np.column_stack([rng.normal(size=(K, 2)), rng.uniform(-3, 3, K)])
    Rz = np.broadcast_to(np.diag([0.05**2, 0.05**2, 0.15**2]), (K, 3, 3))
    xu, Pu, mu_u = imm.update_batch(xb, Pb, cb, z, Rz)
    for k in range(K):
        x1, P1, c1 = tracking_spec.predict(xs[k], Ps[k], mu[k], 0.1, noises, R)
        assert np.allclose(xb[k], x1) and np.allclose(Pb[k], P1) and np.allclose(cb[k], c1)
        x2, P2, mu2, _ = tracking_spec.update(x1, P1, c1, z[k], Rz[k])
        assert np.allclose(xu[k], x2) and np.allclose(Pu[k], P2) and np.allclose(mu_u[k], mu2)
