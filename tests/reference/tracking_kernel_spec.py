"""Numpy specification of `central_layer.tracking_kernel` (the IMM over CVTR models, `imm.py`, of
EKFs with the CVTR motion model, `ekf.py`).

EKF (`ekf.py`'s module docstring states the model): `cvtr_step_and_jacobian`, `process_noise`,
`damped_step`, `ekf_predict`, `ekf_update`, `ekf_update_batch` (the kernels' `_model_step`,
`_process_noise` and the update of `_update_track`).

Single track: `transition_matrix`, `predict` (mix, predict every model), `update` (update every
model, model probabilities), `combine` (the IMM output); batched over K tracks with the arrays of
the kernels (xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M)): `predict_batch` (= `imm_predict`'s
first outputs), `update_batch` (= `imm_update`'s), `combine_batch` (= `imm_combine`). The EKF
steps are the EKF forms above; the floors and the Taylor order are `imm`'s
constants, as the kernels are passed them. Test-only: no production module imports this.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from central_layer import ekf
from schemas import geometry
from central_layer.ekf import _SMALL_TURN, IV, IW, IX, IY, IYAW, STATE_DIM, ProcessNoise
from central_layer.imm import _C_FLOOR, _EXPM_ORDER, _MU_FLOOR


# ------------------------------------------------ the EKF's motion and measurement models (`central_layer.ekf`)
def _turn_terms(yaw: np.ndarray, w: np.ndarray, T: np.ndarray):
    """A, B, dA/domega, dB/domega of the CVTR step (broadcast shapes)."""
    yaw1 = yaw + w * T
    small = np.abs(w * T) < _SMALL_TURN
    w_safe = np.where(small, 1.0, w)
    c0, s0, c1, s1 = np.cos(yaw), np.sin(yaw), np.cos(yaw1), np.sin(yaw1)
    A_ex = (s1 - s0) / w_safe
    B_ex = (c0 - c1) / w_safe
    # dA/dw = (T cos yaw' - A) / w ; dB/dw = (T sin yaw' - B) / w
    dA_ex = (T * c1 - A_ex) / w_safe
    dB_ex = (T * s1 - B_ex) / w_safe
    T2, T3 = T * T, T * T * T
    A_se = T * c0 - 0.5 * w * T2 * s0 - w * w * T3 / 6.0 * c0
    B_se = T * s0 + 0.5 * w * T2 * c0 - w * w * T3 / 6.0 * s0
    dA_se = -0.5 * T2 * s0 - w * T3 / 3.0 * c0
    dB_se = 0.5 * T2 * c0 - w * T3 / 3.0 * s0
    A = np.where(small, A_se, A_ex)
    B = np.where(small, B_se, B_ex)
    dA = np.where(small, dA_se, dA_ex)
    dB = np.where(small, dB_se, dB_ex)
    return A, B, dA, dB


def cvtr_step_and_jacobian(x: np.ndarray, dt: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """`cvtr_step` and `cvtr_jacobian` of `x (..., 5)` together (one evaluation of A, B): (..., 5), (..., 5, 5).

    x' = x + v A, y' = y + v B, yaw' = yaw + omega T;
    dx'/dyaw = -v B, dx'/dv = A, dx'/domega = v dA/domega
    dy'/dyaw =  v A, dy'/dv = B, dy'/domega = v dB/domega
    dyaw'/domega = T
    """
    x = np.asarray(x, dtype=float)
    T = np.broadcast_to(np.asarray(dt, dtype=float), x.shape[:-1])
    yaw, v, w = x[..., IYAW], x[..., IV], x[..., IW]
    A, B, dA, dB = _turn_terms(yaw, w, T)
    out = x.copy()
    out[..., IX] = x[..., IX] + v * A
    out[..., IY] = x[..., IY] + v * B
    out[..., IYAW] = ekf.wrap_angle(yaw + w * T)
    F = np.broadcast_to(np.eye(STATE_DIM), x.shape[:-1] + (STATE_DIM, STATE_DIM)).copy()
    F[..., IX, IYAW] = -v * B
    F[..., IX, IV] = A
    F[..., IX, IW] = v * dA
    F[..., IY, IYAW] = v * A
    F[..., IY, IV] = B
    F[..., IY, IW] = v * dB
    F[..., IYAW, IW] = T
    return out, F


def cvtr_step(x: np.ndarray, dt: np.ndarray | float) -> np.ndarray:
    """Propagate states `x (..., 5)` by `dt` seconds (scalar or `(...)`)."""
    return cvtr_step_and_jacobian(x, dt)[0]


def cvtr_jacobian(x: np.ndarray, dt: np.ndarray | float) -> np.ndarray:
    """Analytic Jacobian `F = d cvtr_step / d x`, shape `(..., 5, 5)` (see `cvtr_step_and_jacobian`)."""
    return cvtr_step_and_jacobian(x, dt)[1]


def process_noise(x: np.ndarray, dt: np.ndarray | float, noise: ProcessNoise) -> np.ndarray:
    """Discretised process noise `Q (..., 5, 5)` for a step `dt`.

    Continuous white acceleration along the heading e = (cos yaw, sin yaw)
    with density q_a, white yaw acceleration with density q_alpha and a
    lateral random walk n = (-sin yaw, cos yaw) with density q_l:

        Q_pos   = q_a T^3/3 e e^T + q_l T n n^T      Q_pos,v = q_a T^2/2 e
        Q_v     = q_a T
        Q_yaw   = q_alpha T^3/3, Q_yaw,omega = q_alpha T^2/2, Q_omega = q_alpha T

    (additive in T: two half steps give the same Q as one step, which keeps
    re-filtering at arbitrary stamps consistent).
    """
    x = np.asarray(x, dtype=float)
    T = np.abs(np.broadcast_to(np.asarray(dt, dtype=float), x.shape[:-1]))
    qa, qw, ql = noise.accel_sigma**2, noise.yaw_accel_sigma**2, noise.lateral_sigma**2
    c, s = np.cos(x[..., IYAW]), np.sin(x[..., IYAW])
    e = np.stack([c, s], axis=-1)
    n = np.stack([-s, c], axis=-1)
    Q = np.zeros(x.shape[:-1] + (STATE_DIM, STATE_DIM))
    T2, T3 = T * T, T * T * T
    Q[..., :2, :2] = (qa * T3 / 3.0)[..., None, None] * e[..., :, None] * e[..., None, :] + (ql * T)[
        ..., None, None
    ] * n[..., :, None] * n[..., None, :]
    Q[..., :2, IV] = (qa * T2 / 2.0)[..., None] * e
    Q[..., IV, :2] = Q[..., :2, IV]
    Q[..., IV, IV] = qa * T
    Q[..., IYAW, IYAW] = qw * T3 / 3.0
    Q[..., IYAW, IW] = Q[..., IW, IYAW] = qw * T2 / 2.0
    Q[..., IW, IW] = qw * T
    return Q


def damped_step(x: np.ndarray, dt: np.ndarray | float, tau) -> tuple[np.ndarray, np.ndarray]:
    """The damped model's step (module docstring) and its Jacobian: x (..., 5) -> (..., 5), (..., 5, 5).

    With g = e^{-T/tau} and T_e = tau (1 - g) (exact for either sign of T):
        f(x) = [CVTR_{T_e}(x)[:3], v g, omega g],
        F = rows 0..2 of the CVTR Jacobian over T_e, F[v, v] = F[omega, omega] = g.
    """
    T = np.broadcast_to(np.asarray(dt, dtype=float), np.shape(x)[:-1])
    tau = np.broadcast_to(np.asarray(tau, dtype=float), T.shape)
    fin = np.isfinite(tau)  # rows with tau = inf: plain CVTR (g = 1, T_e = T)
    tau_s = np.where(fin, tau, 1.0)
    g = np.where(fin, np.exp(-T / tau_s), 1.0)
    Te = np.where(fin, tau_s * (1.0 - g), T)
    x1, F = cvtr_step_and_jacobian(x, Te)
    x1[..., IV] = np.asarray(x)[..., IV] * g
    x1[..., IW] = np.asarray(x)[..., IW] * g
    F[..., IV, IV] = g
    F[..., IW, IW] = g
    return x1, F


def ekf_predict(x: np.ndarray, P: np.ndarray, dt: np.ndarray | float, noise: ProcessNoise):
    """EKF prediction: x' = f(x, T), P' = F P F^T + Q. Works batched.

    f is the CVTR step, or the damped step if `noise.speed_tau_s` is finite.
    """
    if np.any(np.isfinite(noise.speed_tau_s)):
        x1, F = damped_step(x, dt, noise.speed_tau_s)
    else:
        x1, F = cvtr_step_and_jacobian(x, dt)
    P1 = F @ P @ np.swapaxes(F, -1, -2) + process_noise(x, dt, noise)
    P1 = 0.5 * (P1 + np.swapaxes(P1, -1, -2))
    return x1, P1


@dataclass(frozen=True)
class UpdateResult:
    """Posterior of one EKF update and its innovation statistics."""

    x: np.ndarray  # (5,)
    P: np.ndarray  # (5, 5)
    innovation: np.ndarray  # (m,), yaw component wrapped
    S: np.ndarray  # (m, m) innovation covariance
    nis: float  # normalised innovation squared nu^T S^-1 nu


def ekf_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray) -> UpdateResult:
    """EKF update with a direct measurement of `[x, y]` (m=2) or `[x, y, yaw]` (m=3).

    nu = z - H x (yaw component wrapped to (-pi, pi]); S = H P H^T + R;
    K = P H^T S^-1; x+ = x + K nu; P+ = (I - K H) P (I - K H)^T + K R K^T (Joseph).
    """
    m = int(np.shape(z)[0])
    if m not in (2, 3):
        raise ValueError(f"measurement must have 2 ([x, y]) or 3 ([x, y, yaw]) entries, got {m}")
    H = np.eye(STATE_DIM)[:m]
    nu = np.asarray(z, dtype=float) - x[:m]
    if m == 3:
        nu[2] = float(ekf.wrap_angle(nu[2]))
    S = P[:m, :m] + R
    S = 0.5 * (S + S.T)
    PHt = P[:, :m]
    K = np.linalg.solve(S, PHt.T).T
    x1 = x + K @ nu
    x1[IYAW] = float(ekf.wrap_angle(x1[IYAW]))
    IKH = np.eye(STATE_DIM) - K @ H
    P1 = IKH @ P @ IKH.T + K @ R @ K.T
    P1 = 0.5 * (P1 + P1.T)
    nis = float(nu @ np.linalg.solve(S, nu))
    return UpdateResult(x1, P1, nu, S, nis)


# Reversing the heading and the speed describes the same motion:
# (yaw, v, omega) -> (yaw + pi, -v, omega) leaves every predicted position unchanged.
def ekf_update_batch(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray):
    """Batched EKF update of N states x (N, 5), P (N, 5, 5) with measurements of [x, y, yaw]:
    z (N, 3), R (N, 3, 3). Same equations as `ekf_update` (yaw innovation wrapped, Joseph form).

    A position-only update is the same call with the yaw innovation set to 0 and
    R_yaw huge (the yaw row then carries no information).
    Returns x (N, 5), P (N, 5, 5), nu (N, 3), S (N, 3, 3), nis (N,).
    """
    m = 3
    nu = z - x[:, :m]
    nu[:, 2] = ekf.wrap_angle(nu[:, 2])
    S = P[:, :m, :m] + R
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    PHt = P[:, :, :m]  # (N, 5, 3)
    Sinv = np.linalg.inv(S)
    K = PHt @ Sinv  # (N, 5, 3)
    x1 = x + np.einsum("nij,nj->ni", K, nu)
    x1[:, IYAW] = ekf.wrap_angle(x1[:, IYAW])
    IKH = np.broadcast_to(np.eye(STATE_DIM), P.shape).copy()
    IKH[:, :, :m] -= K
    P1 = IKH @ P @ np.swapaxes(IKH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    P1 = 0.5 * (P1 + np.swapaxes(P1, -1, -2))
    nis = np.einsum("ni,nij,nj->n", nu, Sinv, nu)
    return x1, P1, nu, S, nis


def _expm_small(A: np.ndarray) -> np.ndarray:
    """expm(A) of a small matrix (M, M) by scaling and squaring of the Taylor series.

    expm(A) = (sum_{k<=n} (A / 2^s)^k / k!)^(2^s), with s such that ||A||_1 / 2^s <= 1/2.
    (scipy's expm is exact too but costs milliseconds per call on a loaded machine;
    this is a few dozen 3x3 products.)
    """
    norm = float(np.abs(A).sum(axis=0).max())
    s = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    B = A / (2.0**s)
    E = np.eye(A.shape[0])
    term = np.eye(A.shape[0])
    for k in range(1, _EXPM_ORDER + 1):
        term = term @ B / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def transition_matrix(rates: np.ndarray, dt: float) -> np.ndarray:
    """Pi = expm(Lam |dt|) for a rate matrix `rates (M, M)` (rows sum to 0).

    Two models in closed form: with a = Lam_01, b = Lam_10, s = a + b,
    Pi = [[b + a e, a - a e], [b - b e, a + b e]] / s,  e = exp(-s |dt|).
    More models: `_expm_small`.
    """
    rates = np.asarray(rates, float)
    T = abs(float(dt))
    if rates.shape == (2, 2):
        a, b = rates[0, 1], rates[1, 0]
        s = a + b
        if s <= 0.0:
            return np.eye(2)
        e = np.exp(-s * T)
        return np.array([[b + a * e, a - a * e], [b - b * e, a + b * e]]) / s
    return _expm_small(rates * T)


def _mean(xs: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted mean of states `xs (M, 5)` with weights `w (M,)` (sum 1), yaw by wrapped differences."""
    ref = xs[int(np.argmax(w)), ekf.IYAW]
    d = xs.copy()
    d[:, ekf.IYAW] = ekf.wrap_angle(xs[:, ekf.IYAW] - ref)
    m = w @ d
    m[ekf.IYAW] = float(ekf.wrap_angle(m[ekf.IYAW] + ref))
    return m


def _spread(xs: np.ndarray, Ps: np.ndarray, w: np.ndarray, m: np.ndarray) -> np.ndarray:
    d = xs - m
    d[:, ekf.IYAW] = ekf.wrap_angle(d[:, ekf.IYAW])
    P = np.einsum("i,ijk->jk", w, Ps + d[:, :, None] * d[:, None, :])
    return 0.5 * (P + P.T)


def combine(xs: np.ndarray, Ps: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The IMM output estimate (5,), (5, 5)."""
    m = _mean(xs, mu)
    return m, _spread(xs, Ps, mu, m)


def predict(xs, Ps, mu, dt: float, noises: list[ekf.ProcessNoise], rates: np.ndarray):
    """Mix, then predict every model by dt. Returns xs, Ps, c (predicted model probabilities)."""
    M = xs.shape[0]
    Pi = transition_matrix(rates, dt)
    c = mu @ Pi  # (M,)
    c = np.maximum(c, _C_FLOOR)
    w = (Pi * mu[:, None]) / c[None, :]  # w[i, j] = mu_i|j
    x0 = np.empty_like(xs)
    P0 = np.empty_like(Ps)
    for j in range(M):
        x0[j] = _mean(xs, w[:, j])
        P0[j] = _spread(xs, Ps, w[:, j], x0[j])
    x1 = np.empty_like(xs)
    P1 = np.empty_like(Ps)
    for j in range(M):
        x1[j], P1[j] = ekf_predict(x0[j], P0[j], dt, noises[j])
    return x1, P1, c / c.sum()


def update(xs, Ps, c, z: np.ndarray, R: np.ndarray):
    """Update every model with measurement z (2 or 3 entries). Returns xs, Ps, mu, per-model results."""
    M = xs.shape[0]
    res = [ekf_update(xs[j], Ps[j], z, R) for j in range(M)]
    m = len(z)
    logl = np.array(
        [-0.5 * (r.nis + np.log(np.linalg.det(r.S)) + m * np.log(2.0 * np.pi)) for r in res]
    )
    logl -= logl.max()
    mu = c * np.exp(logl)
    mu = np.maximum(mu / mu.sum(), _MU_FLOOR)
    mu /= mu.sum()
    return np.stack([r.x for r in res]), np.stack([r.P for r in res]), mu, res


# ------------------------------------------------ batched forms (the kernels' arrays)
def _mean_b(xs: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Batched `_mean`: xs (K, M, 5), w (K, M) -> (K, 5)."""
    k = np.arange(xs.shape[0])
    ref = xs[k, np.argmax(w, axis=1), ekf.IYAW]
    d = xs.copy()
    d[..., ekf.IYAW] = ekf.wrap_angle(xs[..., ekf.IYAW] - ref[:, None])
    m = np.einsum("km,kmi->ki", w, d)
    m[:, ekf.IYAW] = ekf.wrap_angle(m[:, ekf.IYAW] + ref)
    return m


def _spread_b(xs, Ps, w, m):
    d = xs - m[:, None, :]
    d[..., ekf.IYAW] = ekf.wrap_angle(d[..., ekf.IYAW])
    P = np.einsum("km,kmij->kij", w, Ps + d[..., :, None] * d[..., None, :])
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def combine_batch(xs: np.ndarray, Ps: np.ndarray, mu: np.ndarray):
    """Batched `combine` (`tracking_kernel.imm_combine`): xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M) -> (K, 5), (K, 5, 5)."""
    m = _mean_b(xs, mu)
    return m, _spread_b(xs, Ps, mu, m)


def _mix_b(xs: np.ndarray, Ps: np.ndarray, w: np.ndarray):
    """Mixed initial conditions of every model at once: xs (K, M, 5), Ps (K, M, 5, 5),
    w (K, M, M) with w[k, i, j] = mu_i|j -> x0 (K, M, 5), P0 (K, M, 5, 5).

    x0_j = ref_j + sum_i w_ij wrap(x_i - ref_j) (yaw; ref_j the yaw of the heaviest i),
    P0_j = sum_i w_ij (P_i + d_ij d_ij^T),  d_ij = x_i - x0_j (yaw wrapped).
    """
    K, M = xs.shape[:2]
    k = np.arange(K)[:, None]
    ref = xs[k, np.argmax(w, axis=1), ekf.IYAW]  # (K, M_j)
    d = np.broadcast_to(xs[:, :, None, :], (K, M, M, 5)).copy()  # (K, i, j, 5)
    d[..., ekf.IYAW] = ekf.wrap_angle(xs[:, :, None, ekf.IYAW] - ref[:, None, :])
    x0 = np.einsum("kij,kijn->kjn", w, d)
    x0[..., ekf.IYAW] = ekf.wrap_angle(x0[..., ekf.IYAW] + ref)
    dd = xs[:, :, None, :] - x0[:, None, :, :]
    dd[..., ekf.IYAW] = ekf.wrap_angle(dd[..., ekf.IYAW])
    P0 = np.einsum("kij,kiab->kjab", w, Ps) + np.einsum("kij,kija,kijb->kjab", w, dd, dd)
    return x0, 0.5 * (P0 + np.swapaxes(P0, -1, -2))


def stack_noise(noises: list[ekf.ProcessNoise], K: int) -> ekf.ProcessNoise:
    """One ProcessNoise of arrays (K * M,) for K tracks x M models (row k * M + j: model j)."""
    def col(name):
        return np.tile(np.array([getattr(n, name) for n in noises], float), K)

    return ekf.ProcessNoise(col("accel_sigma"), col("yaw_accel_sigma"), col("lateral_sigma"), col("speed_tau_s"))


def predict_batch(xs, Ps, mu, dt: float, noises: list[ekf.ProcessNoise], rates: np.ndarray):
    """Batched `predict` (`tracking_kernel.imm_predict`) for K tracks sharing dt and models: xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M).

    All K x M mixed states are predicted in one batched EKF call.
    """
    K, M = mu.shape
    Pi = transition_matrix(rates, dt)
    c = np.maximum(mu @ Pi, _C_FLOOR)  # (K, M)
    w = mu[:, :, None] * Pi[None] / c[:, None, :]  # (K, i, j): mu_i|j
    x0, P0 = _mix_b(xs, Ps, w)
    x1, P1 = ekf_predict(x0.reshape(K * M, 5), P0.reshape(K * M, 5, 5), dt, stack_noise(noises, K))
    return x1.reshape(K, M, 5), P1.reshape(K, M, 5, 5), c / c.sum(axis=1, keepdims=True)


def update_batch(xs, Ps, c, z: np.ndarray, R: np.ndarray):
    """Batched `update` (`tracking_kernel.imm_update`) with [x, y, yaw] measurements z (K, 3) or per model (K, M, 3), R (K, 3, 3)
    (see ekf.update_batch). All K x M models in one batched EKF call.

    Lambda_j ~ exp(-(nis_j + ln det S_j) / 2) (the common (2 pi)^(m/2) cancels), mu_j+ ~ Lambda_j c_j,
    floored at _MU_FLOOR.
    """
    K, M = c.shape
    zz = np.broadcast_to(z[:, None, :] if z.ndim == 2 else z, (K, M, 3)).reshape(K * M, 3)
    RR = np.broadcast_to(R[:, None], (K, M, 3, 3)).reshape(K * M, 3, 3)
    x1, P1, _, S, nis = ekf_update_batch(xs.reshape(K * M, 5), Ps.reshape(K * M, 5, 5), zz.copy(), RR)
    logl = (-0.5 * (nis + np.log(np.linalg.det(S)))).reshape(K, M)
    logl -= logl.max(axis=1, keepdims=True)
    mu = c * np.exp(logl)
    mu = np.maximum(mu / mu.sum(axis=1, keepdims=True), _MU_FLOOR)
    return x1.reshape(K, M, 5), P1.reshape(K, M, 5, 5), mu / mu.sum(axis=1, keepdims=True)


# ------------------------------------------------ scalar helpers and the measurement gate
def wrap_angle(a) -> np.ndarray:
    """Angles wrapped to (-pi, pi] as `tracking_kernel.wrap_angle`, which compiles the house's one
    wrap (`schemas.geometry.wrap_angle`: w = pi - ((pi - a) mod 2 pi), -pi -> pi)."""
    return geometry.wrap_angle(np.asarray(a, dtype=float))


# `tracking_kernel.yaw_gate` outcomes
YAW_NONE, YAW_WITHIN, YAW_BEYOND = 0, 1, 2


def yaw_gate(x, P, rows, yaw, yaw_var, yaw_valid, cols, gate_chi2):
    """The yaw gate of the (track rows[n], detection cols[n]) pairs -> (nu (k,), state (k,)):
    nu = wrap(yaw_d - x_yaw), state YAW_WITHIN if nu^2 / (P_yaw,yaw + yaw_var_d) <= gate_chi2 else
    YAW_BEYOND (a zero variance divides to inf / NaN: beyond); nu = 0, YAW_NONE where the
    detection has no valid yaw (`tracking_kernel.yaw_gate`)."""
    ok = np.asarray(yaw_valid, bool)[cols]
    nu = np.where(ok, wrap_angle(yaw[cols] - x[rows, 2]), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        within = nu * nu / (P[rows, 2, 2] + yaw_var[cols]) <= gate_chi2
    return nu, np.where(ok, np.where(within, YAW_WITHIN, YAW_BEYOND), YAW_NONE).astype(np.int64)
