"""Numpy specification of `central_layer.tracking_kernel` (the IMM over CVTR models, `imm.py`).

Single track: `transition_matrix`, `predict` (mix, predict every model), `update` (update every
model, model probabilities), `combine` (the IMM output); batched over K tracks with the arrays of
the kernels (xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M)): `predict_batch` (= `imm_predict`'s
first outputs), `update_batch` (= `imm_update`'s), `combine_batch` (= `imm_combine`). The EKF
steps are `central_layer.ekf`'s numpy forms; the floors and the Taylor order are `imm`'s
constants, as the kernels are passed them. Test-only: no production module imports this.
"""

from __future__ import annotations

import numpy as np

from central_layer import ekf
from central_layer.imm import _C_FLOOR, _EXPM_ORDER, _MU_FLOOR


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
        x1[j], P1[j] = ekf.predict(x0[j], P0[j], dt, noises[j])
    return x1, P1, c / c.sum()


def update(xs, Ps, c, z: np.ndarray, R: np.ndarray):
    """Update every model with measurement z (2 or 3 entries). Returns xs, Ps, mu, per-model results."""
    M = xs.shape[0]
    res = [ekf.update(xs[j], Ps[j], z, R) for j in range(M)]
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
    x1, P1 = ekf.predict(x0.reshape(K * M, 5), P0.reshape(K * M, 5, 5), dt, stack_noise(noises, K))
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
    x1, P1, _, S, nis = ekf.update_batch(xs.reshape(K * M, 5), Ps.reshape(K * M, 5, 5), zz.copy(), RR)
    logl = (-0.5 * (nis + np.log(np.linalg.det(S)))).reshape(K, M)
    logl -= logl.max(axis=1, keepdims=True)
    mu = c * np.exp(logl)
    mu = np.maximum(mu / mu.sum(axis=1, keepdims=True), _MU_FLOOR)
    return x1.reshape(K, M, 5), P1.reshape(K, M, 5, 5), mu / mu.sum(axis=1, keepdims=True)


# ------------------------------------------------ scalar helpers and the measurement gate
def wrap_angle(a) -> np.ndarray:
    """Angles wrapped to (-pi, pi] as `tracking_kernel.wrap_angle`: an angle already in (-pi, pi] as
    it is, else w = ((a + pi) mod 2 pi) - pi with -pi -> pi (`ekf.wrap_angle`)."""
    a = np.asarray(a, dtype=float)
    return np.where((a > -np.pi) & (a <= np.pi), a, ekf.wrap_angle(a))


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
