"""Interacting multiple model (IMM) filter over CVTR models of different process noise (and dynamics).

People mostly walk steadily (a low-noise CVTR model gives precise velocities,
which is what extrapolation over the network delay needs) and now and then
stop, turn or sidestep (a high-noise CVTR model follows that without losing
the track). The IMM (Blom and Bar-Shalom 1988) runs both and weighs them by
how well each explains the measurements (the tracker adds, for people, a
third model in which speed and turn rate decay: someone coming to a stop,
the damped model of `ekf.py`). M models; arrays `xs (M, 5)`,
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

Implementation: the tracker runs these equations as compiled kernels on the batched arrays
(`tracking_kernel.py`, through `predict_combined`, `update_combined`, `update_detections`,
`predict_batch`, `update_batch`, `combine_batch`): numpy's per-call overhead made a batched step
~150 array calls (~1 ms for 10 tracks); the kernels do it in one call each. Their numpy
specification (single track `predict`, `update`, `combine`; batched `predict_batch`,
`update_batch`, `combine_batch`; `transition_matrix`) is tests/reference/tracking_kernel_spec.py,
and tests/test_kernel_specs.py holds the kernels to it (1e-9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from central_layer import ekf
from central_layer import tracking_kernel as _kernel

# Floor of the updated model probabilities mu_j (no model's weight reaches 0, so each can take over again).
_MU_FLOOR = 1e-4
# Floor of the predicted model probabilities c_j before mixing (avoids 0 / 0 in mu_i|j).
_C_FLOOR = 1e-12


# Taylor order of the small-matrix exponential (truncation < 0.5^11 / 11! ~ 1e-11 after scaling).
_EXPM_ORDER = 10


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
    """Mix, predict every model by dt, then combine, in one kernel call
    (`tracking_kernel.imm_predict`): xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M) ->
    xs (K, M, 5), Ps (K, M, 5, 5), c (K, M), x (K, 5), P (K, 5, 5)."""
    K, M = mu.shape
    out = (np.empty((K, M, 5)), np.empty((K, M, 5, 5)), np.empty((K, M)), np.empty((K, 5)), np.empty((K, 5, 5)))
    _kernel.imm_predict(_f8(xs), _f8(Ps), _f8(mu), float(dt), models.rates, models.noise,
                        ekf._SMALL_TURN, _C_FLOOR, _EXPM_ORDER, *out)
    return out


def update_combined(xs, Ps, c, z: np.ndarray, R: np.ndarray):
    """Update every model, then combine, in one kernel call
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
    """Batched `predict` for K tracks sharing dt and models (compiled):
    xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M) -> xs, Ps, c (K, M)."""
    models = noises if isinstance(noises, ModelSet) else ModelSet.of(noises, rates)
    return predict_combined(xs, Ps, mu, dt, models)[:3]


def update_batch(xs, Ps, c, z: np.ndarray, R: np.ndarray):
    """Batched `update` (compiled): z (K, 3) or (K, M, 3), R (K, 3, 3) ->
    xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M)."""
    return update_combined(xs, Ps, c, z, R)[:3]


def combine_batch(xs: np.ndarray, Ps: np.ndarray, mu: np.ndarray):
    """Batched `combine` (compiled): xs (K, M, 5), Ps (K, M, 5, 5),
    mu (K, M) -> (K, 5), (K, 5, 5)."""
    K = mu.shape[0]
    x, P = np.empty((K, 5)), np.empty((K, 5, 5))
    _kernel.imm_combine(_f8(xs), _f8(Ps), _f8(mu), x, P)
    return x, P
