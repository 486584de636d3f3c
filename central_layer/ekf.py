"""Extended Kalman filter with the constant velocity and turn rate (CVTR) model.

State `x = [x, y, yaw, v, omega]` (m, m, rad, m/s, rad/s): position on the
floor, heading (the direction of motion; for a person also the torso's
facing), speed along the heading and turn rate. Pure numpy; time steps are
arguments. Arrays may carry leading batch axes: `x (..., 5)`, `P (..., 5, 5)`.
These functions are the specification of the motion and measurement models; the tracker's
per-step numerics run the same equations compiled (`tracking_kernel.py`, tested against these).

Motion model over a step `T` (exact integration of the CVTR ODE):

    yaw' = yaw + omega T
    x'   = x + v A,   A = (sin(yaw + omega T) - sin yaw) / omega
    y'   = y + v B,   B = (cos yaw - cos(yaw + omega T)) / omega
    v'   = v,  omega' = omega

with the omega -> 0 limit taken by the Taylor series of A and B (no division
by a vanishing omega):

    A = T cos yaw - (omega T^2 / 2) sin yaw - (omega^2 T^3 / 6) cos yaw + O(omega^3)
    B = T sin yaw + (omega T^2 / 2) cos yaw - (omega^2 T^3 / 6) sin yaw + O(omega^3)

Damped variant (a person coming to a stop; `ProcessNoise.speed_tau_s` = tau
finite): speed and turn rate decay together, v(t) = v e^{-t/tau},
omega(t) = omega e^{-t/tau}. The curvature omega/v stays constant, so the path
is the same arc as the CVTR one, run for the arc length v T_e instead of v T:

    T_e = tau (1 - e^{-T/tau})          (-> T as tau -> inf)
    [x', y', yaw'] = CVTR step over T_e,  v' = v e^{-T/tau},  omega' = omega e^{-T/tau}
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.geometry import wrap_angle  # the one wrap to (-pi, pi]; `ekf.wrap_angle` for the models' users

STATE_DIM = 5
IX, IY, IYAW, IV, IW = 0, 1, 2, 3, 4
# |omega T| below this uses the series form of A, B (error ~ (omega T)^3 T).
_SMALL_TURN = 1e-3


@dataclass(frozen=True)
class ProcessNoise:
    """Continuous white-noise intensities of the CVTR model.

    accel_sigma: sqrt of the spectral density of the longitudinal
    acceleration (m/s^2/sqrt(Hz)); yaw_accel_sigma likewise for omega';
    lateral_sigma: lateral position random walk (m/sqrt(s)).
    """

    accel_sigma: float
    yaw_accel_sigma: float
    lateral_sigma: float
    # speed / turn-rate decay time constant (s) of the damped (stopping) model; inf = plain CVTR
    speed_tau_s: float = float("inf")
    # (fields may also be arrays broadcasting to a batch's leading axes: one model per row, imm.stack_noise)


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
    out[..., IYAW] = wrap_angle(yaw + w * T)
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


def predict(x: np.ndarray, P: np.ndarray, dt: np.ndarray | float, noise: ProcessNoise):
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


def update(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray) -> UpdateResult:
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
        nu[2] = float(wrap_angle(nu[2]))
    S = P[:m, :m] + R
    S = 0.5 * (S + S.T)
    PHt = P[:, :m]
    K = np.linalg.solve(S, PHt.T).T
    x1 = x + K @ nu
    x1[IYAW] = float(wrap_angle(x1[IYAW]))
    IKH = np.eye(STATE_DIM) - K @ H
    P1 = IKH @ P @ IKH.T + K @ R @ K.T
    P1 = 0.5 * (P1 + P1.T)
    nis = float(nu @ np.linalg.solve(S, nu))
    return UpdateResult(x1, P1, nu, S, nis)


# Reversing the heading and the speed describes the same motion:
# (yaw, v, omega) -> (yaw + pi, -v, omega) leaves every predicted position unchanged.
_FLIP = np.diag([1.0, 1.0, 1.0, -1.0, 1.0])


def flip_heading(x: np.ndarray, P: np.ndarray):
    """Apply the motion-preserving flip (yaw + pi, -v); covariance by its Jacobian."""
    x1 = x.copy()
    x1[IYAW] = float(wrap_angle(x[IYAW] + np.pi))
    x1[IV] = -x[IV]
    return x1, _FLIP @ P @ _FLIP


def update_batch(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray):
    """Batched EKF update of N states x (N, 5), P (N, 5, 5) with measurements of [x, y, yaw]:
    z (N, 3), R (N, 3, 3). Same equations as `update` (yaw innovation wrapped, Joseph form).

    A position-only update is the same call with the yaw innovation set to 0 and
    R_yaw huge (the yaw row then carries no information).
    Returns x (N, 5), P (N, 5, 5), nu (N, 3), S (N, 3, 3), nis (N,).
    """
    m = 3
    nu = z - x[:, :m]
    nu[:, 2] = wrap_angle(nu[:, 2])
    S = P[:, :m, :m] + R
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    PHt = P[:, :, :m]  # (N, 5, 3)
    Sinv = np.linalg.inv(S)
    K = PHt @ Sinv  # (N, 5, 3)
    x1 = x + np.einsum("nij,nj->ni", K, nu)
    x1[:, IYAW] = wrap_angle(x1[:, IYAW])
    IKH = np.broadcast_to(np.eye(STATE_DIM), P.shape).copy()
    IKH[:, :, :m] -= K
    P1 = IKH @ P @ np.swapaxes(IKH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    P1 = 0.5 * (P1 + np.swapaxes(P1, -1, -2))
    nis = np.einsum("ni,nij,nj->n", nu, Sinv, nu)
    return x1, P1, nu, S, nis
