"""Compiled (numba) kernels of the MPC's per-step QP build: the nominal rollout with its
Jacobians, the convexified human field J1 and the linearised human-clearance rows.

The same mathematics as the numpy specification tests/reference/qp_kernel_spec.py, operation
for operation, step by step:

    linearised_rollout      `kinematics.rollout` + the analytic Jacobians of its step (`tests/reference/qp_kernel_spec.linearise`)
    field_gauss_newton      the Gauss-Newton convexified J1 of `PersonalSpaceField` / `SymmetricField`
                            on the footprint border points (humans far from the whole horizon skipped,
                            as `SocialMPC` does)
    human_clearance_rows    the numpy of tests/reference/qp_kernel_spec.py

Numba, not numpy: a 24-person step evaluates the field on 20 x 24 x 18 footprint points in ~30
array calls of large temporaries, and the clearance rows are ~40 small array calls; compiled
loops do both in a few tens of microseconds. Kernels are compiled eagerly with explicit
signatures and cached on disk (`cache=True`): importing this module is the warm-up.

Arrays are float64 and C-contiguous; K = N_p horizon steps, H humans, M footprint points.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_F8_1 = "float64[::1]"
_F8_2 = "float64[:, ::1]"
_F8_3 = "float64[:, :, ::1]"

# Field kinds of `field_gauss_newton` (params: asymmetric (s_xx, s_yy, k), symmetric (sigma, 0, 0)).
FIELD_ASYMMETRIC = 0
FIELD_SYMMETRIC = 1


@njit("float64(float64)", cache=True)
def _sign(a):  # pragma: no cover - compiled
    """np.sign: -1, 0 or 1."""
    return 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)


@njit(f"void({_F8_1}, {_F8_2}, float64, float64, float64, float64, {_F8_2}, {_F8_3}, {_F8_3})", cache=True)
def linearised_rollout(x0, u, l_f, l_r, t_s, steer_eps, xbar, A, B):  # pragma: no cover - compiled
    """Nominal states and the model's Jacobians along them (paper eqs. 8-11, midpoint heading).

    x0 (3,), u (N, 4) -> xbar (N + 1, 3), A (N, 3, 3), B (N, 3, 4), written in place:
    g = tan(beta) = (l_r tan d_f + l_f tan d_r) / L,  v_c = w sqrt(1 + g^2),  w = (v_f cos d_f + v_r cos d_r) / 2,
    omega = (v_f sin d_f - v_r sin d_r) / L,  th_k = psi_k + atan(g) + T omega / 2,
    x_{k+1} = x_k + T [v_c cos th_k, v_c sin th_k, omega],
    A_k = I + T [[0, 0, -v_c sin th], [0, 0, v_c cos th], [0, 0, 0]],
    B_k = T [[cos th dv_c/du - v_c sin th dth/du], [sin th dv_c/du + v_c cos th dth/du], [domega/du]],
    with the steering clipped ``steer_eps`` inside +-pi/2 (``kinematics._clip_steer``).
    """
    L = l_f + l_r
    lim = math.pi / 2 - steer_eps
    xbar[0, 0], xbar[0, 1], xbar[0, 2] = x0[0], x0[1], x0[2]
    for k in range(u.shape[0]):
        v_f, v_r = u[k, 0], u[k, 1]
        d_f = min(max(u[k, 2], -lim), lim)
        d_r = min(max(u[k, 3], -lim), lim)
        cf, sf, cr, sr = math.cos(d_f), math.sin(d_f), math.cos(d_r), math.sin(d_r)
        g = (l_r * sf / cf + l_f * sr / cr) / L
        sq = math.sqrt(1.0 + g * g)
        w = 0.5 * (v_f * cf + v_r * cr)
        v_c = w * sq
        omega = (v_f * sf - v_r * sr) / L
        th = xbar[k, 2] + math.atan(g) + 0.5 * t_s * omega
        c, s = math.cos(th), math.sin(th)
        xbar[k + 1, 0] = xbar[k, 0] + t_s * (v_c * c)
        xbar[k + 1, 1] = xbar[k, 1] + t_s * (v_c * s)
        xbar[k + 1, 2] = xbar[k, 2] + t_s * omega
        # d/du of g, w, omega; u = [v_f, v_r, d_f, d_r]
        dg = (0.0, 0.0, l_r / (L * cf * cf), l_f / (L * cr * cr))
        dw = (0.5 * cf, 0.5 * cr, -0.5 * v_f * sf, -0.5 * v_r * sr)
        dom = (sf / L, -sr / L, v_f * cf / L, -v_r * cr / L)
        for i in range(3):
            for j in range(3):
                A[k, i, j] = 1.0 if i == j else 0.0
        A[k, 0, 2] = -t_s * v_c * s
        A[k, 1, 2] = t_s * v_c * c
        for j in range(4):
            dvc = sq * dw[j] + (w * g / sq) * dg[j]
            dth = dg[j] / (1.0 + g * g) + 0.5 * t_s * dom[j]
            B[k, 0, j] = t_s * (c * dvc - (v_c * s) * dth)
            B[k, 1, j] = t_s * (s * dvc + (v_c * c) * dth)
            B[k, 2, j] = t_s * dom[j]


@njit(f"void({_F8_2}, {_F8_2}, {_F8_3}, int64, {_F8_1}, float64, float64, {_F8_2}, {_F8_3})", cache=True)
def field_gauss_newton(xs, body, humans, kind, params, weight, cutoff, grad, hess):  # pragma: no cover
    """Gradient and Gauss-Newton Hessian of J1 w.r.t. each step's state, written in place.

    xs (K, 3) nominal states, body (M, 2) footprint border points (body frame), humans (K, H, 3)
    predicted [x, y, theta]; humans farther than ``cutoff`` from the nominal CG at every step are
    skipped. grad (K, 3), hess (K, 3, 3):
        q_j = p_k + R(psi_k) b_j,  dq_j/dx_k = [[1, 0, -(s b_x + c b_y)], [0, 1, c b_x - s b_y]]
        G = (dq_j/dx_k)^T grad_q Omega,  grad_k = (w/M) sum G,  hess_k = (w/M) sum G G^T / (2 Omega)
    Omega and grad_q Omega: eqs. 12-15 for ``FIELD_ASYMMETRIC`` (params s_xx, s_yy, k), the
    isotropic Gaussian exp(-|d|^2 / (2 sigma^2)) for ``FIELD_SYMMETRIC`` (params sigma).
    """
    K, M, H = xs.shape[0], body.shape[0], humans.shape[1]
    scale = weight / M
    grad[:] = 0.0
    hess[:] = 0.0
    if kind == FIELD_ASYMMETRIC:
        ixx, iyy, kk = 1.0 / params[0] ** 2, 1.0 / params[1] ** 2, params[2]
    else:
        ixx, iyy, kk = 1.0 / params[0] ** 2, 0.0, 0.0
    for h in range(H):
        near = False
        for k in range(K):
            if math.hypot(humans[k, h, 0] - xs[k, 0], humans[k, h, 1] - xs[k, 1]) <= cutoff:
                near = True
                break
        if not near:
            continue
        for k in range(K):
            c, s = math.cos(xs[k, 2]), math.sin(xs[k, 2])
            ch, sh = math.cos(humans[k, h, 2]), math.sin(humans[k, h, 2])
            for j in range(M):
                bx, by = body[j, 0], body[j, 1]
                j02 = -(s * bx + c * by)
                j12 = c * bx - s * by
                dx = xs[k, 0] + c * bx - s * by - humans[k, h, 0]
                dy = xs[k, 1] + s * bx + c * by - humans[k, h, 1]
                if kind == FIELD_ASYMMETRIC:
                    d_x = ch * dx + sh * dy
                    d_y = -sh * dx + ch * dy
                    th = math.tanh(0.5 * kk * d_x)
                    gamma = 0.5 * (th + 1.0)
                    e_f = math.exp(-0.5 * (d_x * d_x * ixx + d_y * d_y * iyy))
                    e_r = math.exp(-0.5 * (d_x * d_x + d_y * d_y) * iyy)
                    omega = gamma * e_f + (1.0 - gamma) * e_r
                    dgamma = 0.25 * kk * (1.0 - th * th)
                    g_dx = dgamma * (e_f - e_r) - d_x * (gamma * e_f * ixx + (1.0 - gamma) * e_r * iyy)
                    g_dy = -d_y * iyy * omega
                    gq0 = ch * g_dx - sh * g_dy
                    gq1 = sh * g_dx + ch * g_dy
                else:
                    omega = math.exp(-0.5 * (dx * dx + dy * dy) * ixx)
                    gq0 = -dx * ixx * omega
                    gq1 = -dy * ixx * omega
                G0, G1, G2 = gq0, gq1, gq0 * j02 + gq1 * j12
                grad[k, 0] += scale * G0
                grad[k, 1] += scale * G1
                grad[k, 2] += scale * G2
                r = scale / (2.0 * max(omega, 1e-300))
                hess[k, 0, 0] += r * G0 * G0
                hess[k, 0, 1] += r * G0 * G1
                hess[k, 0, 2] += r * G0 * G2
                hess[k, 1, 1] += r * G1 * G1
                hess[k, 1, 2] += r * G1 * G2
                hess[k, 2, 2] += r * G2 * G2
    for k in range(K):
        hess[k, 1, 0] = hess[k, 0, 1]
        hess[k, 2, 0] = hess[k, 0, 2]
        hess[k, 2, 1] = hess[k, 1, 2]


@njit(f"void({_F8_2}, {_F8_3}, float64, float64, float64, float64, float64, {_F8_3}, {_F8_2})", cache=True)
def human_clearance_rows(xs, humans, half_length, half_width, need, active_range, inf, vals, ub):  # pragma: no cover
    """Linearised clearance rows  -grad d . x - e_k <= -need + dbar - grad d . xbar  of the nearest
    Hc humans per step (Hc = vals.shape[1]), written in place: vals (K, Hc, 3) = -grad d,
    ub (K, Hc) right-hand sides (``inf`` for unused slots and humans whose dbar >= active_range).

    d = signed distance rectangle border -> human centre in the body frame b = R^T (h - p):
    outside d = |b - clamp(b)|, n_b = (b - clamp(b)) / d; inside d = max(|b_x| - a, |b_y| - w/2)
    along that face's normal. grad_p d = -R n_b, dd/dpsi = n_b . (b_y, -b_x).
    """
    K, H, Hc = xs.shape[0], humans.shape[1], vals.shape[1]
    vals[:] = 0.0
    ub[:] = inf
    dist = np.empty(H)
    for k in range(K):
        c, s = math.cos(xs[k, 2]), math.sin(xs[k, 2])
        for h in range(H):
            dist[h] = math.hypot(humans[k, h, 0] - xs[k, 0], humans[k, h, 1] - xs[k, 1])
        order = np.argsort(dist)
        for slot in range(min(H, Hc)):
            h = order[slot]
            d0x, d0y = humans[k, h, 0] - xs[k, 0], humans[k, h, 1] - xs[k, 1]
            bx = c * d0x + s * d0y
            by = -s * d0x + c * d0y
            dx = bx - min(max(bx, -half_length), half_length)
            dy = by - min(max(by, -half_width), half_width)
            out = math.hypot(dx, dy)
            ex, ey = abs(bx) - half_length, abs(by) - half_width
            if out < 1e-9:  # centre inside the footprint: the nearest face's normal
                if ex > ey:
                    nbx, nby = _sign(bx + 1e-12), 0.0
                else:
                    nbx, nby = 0.0, _sign(by + 1e-12)
                dbar = max(ex, ey)
            else:
                nbx, nby = dx / max(out, 1e-9), dy / max(out, 1e-9)
                dbar = out
            gX = -(c * nbx - s * nby)
            gY = -(s * nbx + c * nby)
            gP = nbx * by - nby * bx
            vals[k, slot, 0], vals[k, slot, 1], vals[k, slot, 2] = -gX, -gY, -gP
            if dbar < active_range:
                ub[k, slot] = -need + dbar - (gX * xs[k, 0] + gY * xs[k, 1] + gP * xs[k, 2])
