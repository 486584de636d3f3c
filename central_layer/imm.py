"""Interacting multiple model (IMM) filter over CVTR models of different process noise (and dynamics).

People mostly walk steadily (a low-noise CVTR model gives precise velocities,
which is what extrapolation over the network delay needs) and now and then
stop, turn or sidestep (a high-noise CVTR model follows that without losing
the track). The IMM (Blom and Bar-Shalom 1988) runs both and weighs them by
how well each explains the measurements (the tracker adds, for people, a
third model in which speed and turn rate decay: someone coming to a stop,
`ekf.damped_step`). M models; arrays `xs (M, 5)`,
`Ps (M, 5, 5)`, model probabilities `mu (M,)`.

Model switching is a continuous-time Markov chain with rate matrix `Lam`
(`Lam[i, j]` = rate i -> j, rows summing to 0); over a step T the transition
matrix is `Pi = expm(Lam T)`.

Mixing (before predicting):     c_j = sum_i Pi_ij mu_i,  mu_i|j = Pi_ij mu_i / c_j,
    x0_j = sum_i mu_i|j x_i,    P0_j = sum_i mu_i|j (P_i + (x_i - x0_j)(x_i - x0_j)^T)
Update (each model j):          Lambda_j = N(nu_j; 0, S_j),  mu_j+ = Lambda_j c_j / sum_k Lambda_k c_k
Output:                         x = sum_j mu_j x_j,  P = sum_j mu_j (P_j + (x_j - x)(x_j - x)^T)

Yaw is an angle: means are taken of wrapped differences to a reference
(`x_ref + sum mu wrap(x_i - x_ref)`), never of raw angles.

Implementations: the numpy forms here (single track: `predict`, `update`, `combine`; batched:
`*_batch_reference`) are the specification and the test oracle. The tracker runs the same
equations as compiled kernels on the batched arrays (`tracking_kernel.py`, through
`predict_combined`, `update_combined`, `update_detections`, `predict_batch`, `update_batch`,
`combine_batch`): numpy's per-call overhead made a batched step ~150 array calls (~1 ms for 10
tracks); the kernels do it in one call each. tests/test_cl_ekf.py holds them to the reference (1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from central_layer import ekf
from central_layer import tracking_kernel as _kernel

_MU_FLOOR = 1e-4
# Floor of the predicted model probabilities c_j before mixing (avoids 0 / 0 in mu_i|j).
_C_FLOOR = 1e-12


# Taylor order of the small-matrix exponential (truncation < 0.5^11 / 11! ~ 1e-11 after scaling).
_EXPM_ORDER = 10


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


# ------------------------------------------------ batched forms: numpy reference
# The specification of the compiled kernels (`tracking_kernel`, used through `predict_batch`,
# `update_batch`, `combine_batch` below); kept as the test oracle, not used by the tracker.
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


def combine_batch_reference(xs: np.ndarray, Ps: np.ndarray, mu: np.ndarray):
    """Numpy reference of `combine_batch` (batched `combine`): xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M) -> (K, 5), (K, 5, 5)."""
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


def predict_batch_reference(xs, Ps, mu, dt: float, noises: list[ekf.ProcessNoise], rates: np.ndarray):
    """Numpy reference of `predict_batch` (batched `predict` for K tracks sharing dt and models: xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M).

    All K x M mixed states are predicted in one batched EKF call.
    """
    K, M = mu.shape
    Pi = transition_matrix(rates, dt)
    c = np.maximum(mu @ Pi, _C_FLOOR)  # (K, M)
    w = mu[:, :, None] * Pi[None] / c[:, None, :]  # (K, i, j): mu_i|j
    x0, P0 = _mix_b(xs, Ps, w)
    x1, P1 = ekf.predict(x0.reshape(K * M, 5), P0.reshape(K * M, 5, 5), dt, stack_noise(noises, K))
    return x1.reshape(K, M, 5), P1.reshape(K, M, 5, 5), c / c.sum(axis=1, keepdims=True)


def update_batch_reference(xs, Ps, c, z: np.ndarray, R: np.ndarray):
    """Numpy reference of `update_batch` (batched `update` with [x, y, yaw] measurements z (K, 3) or per model (K, M, 3), R (K, 3, 3)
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


# ------------------------------------------------- batched forms: compiled kernels (used)
@dataclass(frozen=True)
class ModelSet:
    """A model set in the kernels' form: rates (M, M) (Lam), noise (M, 4) per model
    [accel_sigma, yaw_accel_sigma, lateral_sigma, speed_tau_s] (C-contiguous float64)."""

    rates: np.ndarray
    noise: np.ndarray

    @classmethod
    def of(cls, noises: list[ekf.ProcessNoise], rates: np.ndarray) -> "ModelSet":
        table = [[n.accel_sigma, n.yaw_accel_sigma, n.lateral_sigma, n.speed_tau_s] for n in noises]
        return cls(np.ascontiguousarray(rates, dtype=float), np.ascontiguousarray(table, dtype=float))

    @property
    def m(self) -> int:
        return int(self.rates.shape[0])


def _f8(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def predict_combined(xs, Ps, mu, dt: float, models: ModelSet):
    """Compiled `predict_batch_reference` followed by `combine_batch_reference`, one kernel call
    (`tracking_kernel.imm_predict`): xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M) ->
    xs (K, M, 5), Ps (K, M, 5, 5), c (K, M), x (K, 5), P (K, 5, 5)."""
    K, M = mu.shape
    out = (np.empty((K, M, 5)), np.empty((K, M, 5, 5)), np.empty((K, M)), np.empty((K, 5)), np.empty((K, 5, 5)))
    _kernel.imm_predict(_f8(xs), _f8(Ps), _f8(mu), float(dt), models.rates, models.noise,
                        ekf._SMALL_TURN, _C_FLOOR, _EXPM_ORDER, *out)
    return out


def update_combined(xs, Ps, c, z: np.ndarray, R: np.ndarray):
    """Compiled `update_batch_reference` followed by `combine_batch_reference`, one kernel call
    (`tracking_kernel.imm_update`): z (K, 3) or per model (K, M, 3), R (K, 3, 3) ->
    xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M), x (K, 5), P (K, 5, 5), nis (K, M)."""
    K, M = c.shape
    if z.ndim == 2:
        z = np.repeat(z[:, None, :], M, axis=1)
    out = (np.empty((K, M, 5)), np.empty((K, M, 5, 5)), np.empty((K, M)), np.empty((K, 5)), np.empty((K, 5, 5)),
           np.empty((K, M)))
    _kernel.imm_update(_f8(xs), _f8(Ps), _f8(c), _f8(z), _f8(R), _MU_FLOOR, *out)
    return out


def update_detections(xs, Ps, c, pos, pos_cov, yaw, yaw_var, rows, use_yaw, no_yaw_var: float):
    """`update_combined` with the measurements gathered from a detection set (one kernel call,
    `tracking_kernel.imm_update_detections`): track k gets detection rows[k] of pos (D, 2),
    pos_cov (D, 2, 2), yaw (D,), yaw_var (D,); where not use_yaw[k] position only (each model's
    own yaw as measurement, R_yaw = no_yaw_var). Returns xs, Ps, mu, x, P, nis as `update_combined`."""
    K, M = c.shape
    out = (np.empty((K, M, 5)), np.empty((K, M, 5, 5)), np.empty((K, M)), np.empty((K, 5)), np.empty((K, 5, 5)),
           np.empty((K, M)))
    _kernel.imm_update_detections(_f8(xs), _f8(Ps), _f8(c), _f8(pos), _f8(pos_cov), _f8(yaw), _f8(yaw_var),
                                  np.ascontiguousarray(rows, dtype=np.int64), np.ascontiguousarray(use_yaw, dtype=bool),
                                  float(no_yaw_var), _MU_FLOOR, *out)
    return out


def predict_batch(xs, Ps, mu, dt: float, noises: list[ekf.ProcessNoise] | ModelSet, rates: np.ndarray | None = None):
    """Batched `predict` for K tracks sharing dt and models (compiled; = `predict_batch_reference`):
    xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M) -> xs, Ps, c (K, M)."""
    models = noises if isinstance(noises, ModelSet) else ModelSet.of(noises, rates)
    return predict_combined(xs, Ps, mu, dt, models)[:3]


def update_batch(xs, Ps, c, z: np.ndarray, R: np.ndarray):
    """Batched `update` (compiled; = `update_batch_reference`): z (K, 3) or (K, M, 3), R (K, 3, 3) ->
    xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M)."""
    return update_combined(xs, Ps, c, z, R)[:3]


def combine_batch(xs: np.ndarray, Ps: np.ndarray, mu: np.ndarray):
    """Batched `combine` (compiled; = `combine_batch_reference`): xs (K, M, 5), Ps (K, M, 5, 5),
    mu (K, M) -> (K, 5), (K, 5, 5)."""
    K = mu.shape[0]
    x, P = np.empty((K, 5)), np.empty((K, 5, 5))
    _kernel.imm_combine(_f8(xs), _f8(Ps), _f8(mu), x, P)
    return x, P
