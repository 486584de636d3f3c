"""Kinematic model of the four-wheel-steered bed (paper eqs. 8-11), its
discretisation and analytic linearisation.

State ``x = [X, Y, psi]`` (CG position, heading), input ``u = [v_f, v_r, d_f, d_r]``
(front/rear wheel speeds, front/rear steering angles). All functions are
vectorised over leading dimensions: ``x (..., 3)``, ``u (..., 4)``.
"""

from __future__ import annotations

import numpy as np

# The paper's model is singular at |d| = pi/2 (tan); it is evaluated with the
# steering clipped this far inside +-pi/2 so that it stays finite.
STEER_EPS = 1e-3


def _clip_steer(d: np.ndarray) -> np.ndarray:
    return np.clip(d, -np.pi / 2 + STEER_EPS, np.pi / 2 - STEER_EPS)


def no_slip_residual(u: np.ndarray) -> np.ndarray:
    """h(u) = v_f cos d_f - v_r cos d_r  (longitudinal wheel velocities must agree), ``(...,)``."""
    u = np.asarray(u, dtype=float)
    return u[..., 0] * np.cos(u[..., 2]) - u[..., 1] * np.cos(u[..., 3])


def no_slip_gradient(u: np.ndarray) -> np.ndarray:
    """grad h(u) = [cos d_f, -cos d_r, -v_f sin d_f, v_r sin d_r], ``(..., 4)``."""
    u = np.asarray(u, dtype=float)
    return np.stack(
        [np.cos(u[..., 2]), -np.cos(u[..., 3]), -u[..., 0] * np.sin(u[..., 2]), u[..., 1] * np.sin(u[..., 3])], -1
    )


def slip_angle(u: np.ndarray, l_f: float, l_r: float) -> np.ndarray:
    """Eq. 8: beta = atan((l_r tan d_f + l_f tan d_r) / (l_f + l_r))."""
    u = np.asarray(u, dtype=float)
    return np.arctan((l_r * np.tan(_clip_steer(u[..., 2])) + l_f * np.tan(_clip_steer(u[..., 3]))) / (l_f + l_r))


def derivatives(x: np.ndarray, u: np.ndarray, l_f: float, l_r: float) -> np.ndarray:
    """Continuous-time model, paper eqs. 8-11, ``(..., 3)``.

    beta = atan((l_r tan d_f + l_f tan d_r)/(l_f + l_r))            (8)
    v_c  = (v_f cos d_f + v_r cos d_r) / (2 cos beta)               (9)
    X' = v_c cos(psi + beta),  Y' = v_c sin(psi + beta)             (10)
    psi' = (v_f sin d_f - v_r sin d_r) / (l_f + l_r)                (11)
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    beta = slip_angle(u, l_f, l_r)
    v_c = (u[..., 0] * np.cos(u[..., 2]) + u[..., 1] * np.cos(u[..., 3])) / (2.0 * np.cos(beta))
    psi_dot = (u[..., 0] * np.sin(u[..., 2]) - u[..., 1] * np.sin(u[..., 3])) / (l_f + l_r)
    th = x[..., 2] + beta
    return np.stack([v_c * np.cos(th), v_c * np.sin(th), psi_dot], -1)


def _terms(x: np.ndarray, u: np.ndarray, l_f: float, l_r: float, t_s: float):
    """Common terms of the discrete model and its Jacobians (see ``step``)."""
    L = l_f + l_r
    v_f, v_r = u[..., 0], u[..., 1]
    d_f, d_r = _clip_steer(u[..., 2]), _clip_steer(u[..., 3])
    cf, sf, cr, sr = np.cos(d_f), np.sin(d_f), np.cos(d_r), np.sin(d_r)
    g = (l_r * sf / cf + l_f * sr / cr) / L                 # tan(beta)
    sq = np.sqrt(1.0 + g * g)                               # 1 / cos(beta)
    w = 0.5 * (v_f * cf + v_r * cr)
    v_c = w * sq
    omega = (v_f * sf - v_r * sr) / L
    th = x[..., 2] + np.arctan(g) + 0.5 * t_s * omega       # midpoint course angle
    return L, v_f, v_r, cf, sf, cr, sr, g, sq, w, v_c, omega, th


def step(x: np.ndarray, u: np.ndarray, l_f: float, l_r: float, t_s: float) -> np.ndarray:
    """Discrete model with the heading at mid-step (second order in T_s):

    psi_{k+1} = psi_k + T omega,  [X, Y]_{k+1} = [X, Y]_k + T v_c [cos, sin](psi_k + beta + T omega / 2)
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    *_, v_c, omega, th = _terms(x, u, l_f, l_r, t_s)
    return x + t_s * np.stack([v_c * np.cos(th), v_c * np.sin(th), omega], -1)


def rollout(x0: np.ndarray, u_seq: np.ndarray, l_f: float, l_r: float, t_s: float) -> np.ndarray:
    """States ``(N+1, 3)`` from ``x0 (3,)`` under inputs ``u_seq (N, 4)`` (repeated ``step``).

    Since omega, beta and v_c depend on u only, the recursion is closed-form:
    psi_k = psi_0 + T cumsum(omega), [X, Y]_k = [X, Y]_0 + T cumsum(v_c [cos, sin](psi_k + beta + T omega/2)).
    """
    u_seq = np.asarray(u_seq, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    *_, g, sq, w, v_c, omega, _ = _terms(np.zeros((len(u_seq), 3)), u_seq, l_f, l_r, t_s)
    psi = x0[2] + t_s * np.concatenate([[0.0], np.cumsum(omega)])
    th = psi[:-1] + np.arctan(g) + 0.5 * t_s * omega
    xs = np.empty((len(u_seq) + 1, 3))
    xs[0] = x0
    xs[1:, 0] = x0[0] + t_s * np.cumsum(v_c * np.cos(th))
    xs[1:, 1] = x0[1] + t_s * np.cumsum(v_c * np.sin(th))
    xs[:, 2] = psi
    return xs


def inverse_body_velocity(v_x, v_y, omega, l_f: float, l_r: float) -> np.ndarray:
    """Inputs that realise a body-frame CG velocity ``(v_x, v_y)`` and yaw rate without slip.

    Front wheel velocity (v_x, v_y + l_f omega), rear (v_x, v_y - l_r omega); the wheel
    speed is signed so that |d| <= pi/2: v = sign(v_x) |.|, d = atan(lateral / v_x).
    Returns ``(..., 4)``.
    """
    v_x, v_y, omega = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (v_x, v_y, omega)))
    lat_f = v_y + l_f * omega
    lat_r = v_y - l_r * omega
    sgn = np.where(v_x < 0, -1.0, 1.0)
    v_f = sgn * np.hypot(v_x, lat_f)
    v_r = sgn * np.hypot(v_x, lat_r)
    d_f = np.arctan2(sgn * lat_f, np.abs(v_x))
    d_r = np.arctan2(sgn * lat_r, np.abs(v_x))
    return np.stack([v_f, v_r, d_f, d_r], -1)
