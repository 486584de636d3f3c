"""Numpy specification of `central_layer.planning.qp_kernel` (the MPC's per-step QP build).

    linearised_rollout      `kinematics.rollout` + `linearise` (below) at the rolled-out states
    field_gauss_newton      `convexified_cost` (below) of the field on the footprint border points,
                            humans farther than the cutoff from the whole horizon left out
    human_clearance_rows    the linearised clearance rows in numpy (below)

Each function takes the kernel's inputs and returns its outputs (the kernels write them into
arrays given). Test-only.
"""

from __future__ import annotations

import numpy as np

from central_layer.planning import qp_kernel
from central_layer.planning.ps_field import PersonalSpaceField
from schemas import kinematics as kin


def linearise(x: np.ndarray, u: np.ndarray, l_f: float, l_r: float, t_s: float):
    """Analytic Jacobians of `kinematics.step`: (x_next ``(..., 3)``, A ``(..., 3, 3)``, B ``(..., 3, 4)``).

    x_{k+1} ~= x_next + A (x - x_bar) + B (u - u_bar) with
    A = I + T [[0, 0, -v_c sin th], [0, 0, v_c cos th], [0, 0, 0]],
    B = T [[cos th dv_c/du - v_c sin th dth/du], [sin th dv_c/du + v_c cos th dth/du], [domega/du]],
    v_c = w sqrt(1 + g^2), th = psi + atan(g) + T omega / 2, g = tan(beta).
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    L, v_f, v_r, cf, sf, cr, sr, g, sq, w, v_c, omega, th = kin._terms(x, u, l_f, l_r, t_s)
    z = np.zeros_like(g)
    # d/du of g, w, omega; u = [v_f, v_r, d_f, d_r]
    dg = np.stack([z, z, l_r / (L * cf * cf), l_f / (L * cr * cr)], -1)
    dw = np.stack([0.5 * cf, 0.5 * cr, -0.5 * v_f * sf, -0.5 * v_r * sr], -1)
    dom = np.stack([sf / L, -sr / L, v_f * cf / L, -v_r * cr / L], -1)
    dvc = sq[..., None] * dw + (w * g / sq)[..., None] * dg
    dth = dg / (1.0 + g * g)[..., None] + 0.5 * t_s * dom
    c, s = np.cos(th)[..., None], np.sin(th)[..., None]
    B = t_s * np.stack([c * dvc - (v_c[..., None] * s) * dth, s * dvc + (v_c[..., None] * c) * dth, dom], -2)
    A = np.broadcast_to(np.eye(3), x.shape[:-1] + (3, 3)).copy()
    A[..., 0, 2] = -t_s * v_c * np.sin(th)
    A[..., 1, 2] = t_s * v_c * np.cos(th)
    x_next = x + t_s * np.stack([v_c * np.cos(th), v_c * np.sin(th), omega], -1)
    return x_next, A, B


def linearised_rollout(x0, u, l_f, l_r, t_s):
    """xbar ``(K+1, 3)`` = rollout of x0 ``(3,)`` under u ``(K, 4)``; A ``(K, 3, 3)``, B ``(K, 3, 4)``
    the Jacobians of the step at xbar[:-1] (paper eqs. 8-11, Euler step t_s)."""
    xbar = kin.rollout(x0, u, l_f, l_r, t_s)
    _, A, B = linearise(xbar[:-1], u, l_f, l_r, t_s)
    return xbar, A, B


def footprint_jacobian(xs, body):
    """World points ``(K, M, 2)`` of body-frame points body ``(M, 2)`` at poses xs ``(K, 3)``,
    p = X + R(psi) b, and their Jacobians d p / d [X, Y, psi] ``(K, M, 2, 3)``."""
    c, s = np.cos(xs[:, 2])[:, None], np.sin(xs[:, 2])[:, None]
    bx, by = body[:, 0], body[:, 1]
    pts = np.stack([xs[:, 0:1] + c * bx - s * by, xs[:, 1:2] + s * bx + c * by], -1)
    jac = np.zeros(pts.shape[:2] + (2, 3))
    jac[..., 0, 0] = jac[..., 1, 1] = 1.0
    jac[..., 0, 2] = -(s * bx + c * by)
    jac[..., 1, 2] = c * bx - s * by
    return pts, jac


def field_kind(field):
    """(kind, params ``(3,)``) of a field, as `field_gauss_newton` takes them."""
    if isinstance(field, PersonalSpaceField):
        return qp_kernel.FIELD_ASYMMETRIC, np.array([field.s_xx, field.s_yy, field.k], float)
    return qp_kernel.FIELD_SYMMETRIC, np.array([field.sigma, 0.0, 0.0], float)


def convexified_cost(field, points: np.ndarray, jac: np.ndarray, humans: np.ndarray, weight: float,
                     valid: np.ndarray | None = None):
    """Value, gradient and Gauss-Newton Hessian of J1 w.r.t. each step's state.

    J1_k = (w / M) sum_{h, j} Omega(q_j(x_k), human_{k,h}); with r = sqrt(Omega):
    grad = (w/M) sum J_j^T grad_q Omega,  H = (w/M) sum G G^T / (2 Omega), G = J_j^T grad_q Omega
    (the Gauss-Newton Hessian of (sqrt Omega)^2: PSD by construction, so the QP stays convex).

    points ``(K, M, 2)``, jac ``(K, M, 2, 3)`` = dq_j/dx_k, humans ``(K, H, 3)``,
    valid ``(H,)`` bool or None -> (cost ``(K,)``, grad ``(K, 3)``, hess ``(K, 3, 3)``).
    """
    K, M = points.shape[:2]
    if humans.shape[1] == 0:
        return np.zeros(K), np.zeros((K, 3)), np.zeros((K, 3, 3))
    omega, g = field.value_grad(points, humans)            # (K,H,M), (K,H,M,2)
    if valid is not None:
        omega = omega * valid[None, :, None]
        g = g * valid[None, :, None, None]
    # G = J_j^T grad_q Omega, (K,H,M,3)
    G = g[..., 0:1] * jac[:, None, :, 0, :] + g[..., 1:2] * jac[:, None, :, 1, :]
    scale = weight / M
    cost = scale * omega.sum((1, 2))
    grad = scale * G.sum((1, 2))
    Gw = (G / np.sqrt(2.0 * np.maximum(omega, 1e-300))[..., None]).reshape(K, -1, 3)
    hess = scale * (Gw.transpose(0, 2, 1) @ Gw)
    return cost, grad, hess


def field_gauss_newton(xs, body, humans, field, weight, cutoff):
    """(grad ``(K, 3)``, hess ``(K, 3, 3)``) of the Gauss-Newton convexified field cost J1 of the
    humans ``(K, H, 3)`` (those within cutoff of some horizon step) on the footprint points."""
    near = np.min(np.linalg.norm(humans[..., :2] - xs[:, None, :2], axis=-1), axis=0) <= cutoff
    pts, jac = footprint_jacobian(xs, body)
    _, grad, hess = convexified_cost(field, pts, jac, humans[:, near], weight)
    return grad, hess


def human_clearance_rows(xs, hp, half_length, half_width, need, active_range, inf, Hc):
    """Specification of `qp_kernel.human_clearance_rows` (same arguments, the outputs returned):
    (vals ``(K, Hc, 3)``, ub ``(K, Hc)``, ``inf`` for unused slots and dbar >= active_range).

    -grad d . x - e_k <= -need + dbar - grad d . xbar  for the nearest Hc humans per step.
    d = signed distance rectangle border -> human centre; in the body frame b = R^T (h - p),
    outside: d = |b - clamp(b)|, n_b = (b - clamp(b)) / d; inside: d = max(|b_x| - a, |b_y| - w/2)
    along that face's normal. grad_p d = -R n_b, d d/d psi = n_b . (b_y, -b_x).
    xs ``(K, 3)``, hp ``(K, H, 3)``.
    """
    ha, hw = half_length, half_width
    c, s = np.cos(xs[:, 2]), np.sin(xs[:, 2])
    d0 = hp[..., :2] - xs[:, None, 0:2]                                    # (K,H,2)
    dist0 = np.linalg.norm(d0, axis=-1)
    order = np.argsort(dist0, axis=1)[:, :Hc]
    hsel = np.take_along_axis(d0, order[..., None], axis=1)               # (K,h,2)
    cN, sN = c[:, None], s[:, None]
    bx = cN * hsel[..., 0] + sN * hsel[..., 1]
    by = -sN * hsel[..., 0] + cN * hsel[..., 1]
    cx, cy = np.clip(bx, -ha, ha), np.clip(by, -hw, hw)
    dx, dy = bx - cx, by - cy
    out = np.hypot(dx, dy)
    inside = out < 1e-9
    ex, ey = np.abs(bx) - ha, np.abs(by) - hw
    fx = ex > ey
    nbx = np.where(inside, np.where(fx, np.sign(bx + 1e-12), 0.0), dx / np.maximum(out, 1e-9))
    nby = np.where(inside, np.where(fx, 0.0, np.sign(by + 1e-12)), dy / np.maximum(out, 1e-9))
    dbar = np.where(inside, np.maximum(ex, ey), out)
    gX = -(cN * nbx - sN * nby)
    gY = -(sN * nbx + cN * nby)
    gP = nbx * by - nby * bx
    grad = np.stack([gX, gY, gP], -1)                                      # (K,h,3)
    rhs = -need + dbar - np.einsum("khi,ki->kh", grad, xs)
    rhs = np.where(dbar < active_range, rhs, inf)
    K, h = xs.shape[0], hsel.shape[1]
    vals = np.zeros((K, Hc, 3))
    vals[:, :h] = -grad
    ub = np.full((K, Hc), inf)
    ub[:, :h] = rhs
    return vals, ub
