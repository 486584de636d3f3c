"""Compiled (numba) kernels of the IMM-EKF's per-step numerics, on batched track arrays.

The same mathematics as the numpy specification tests/reference/tracking_kernel_spec.py
(the IMM's `predict_batch`, `update_batch`, `combine_batch`, `transition_matrix`; the EKF's
`cvtr_step_and_jacobian`, `damped_step`, `process_noise`, `ekf_update_batch`; the models:
`ekf.py`), operation for operation, track by track and model by model in compiled code; and the tracker's yaw gate of its
(track, detection) pairs (`yaw_gate`). K tracks sharing one model set of M models; arrays (all
float64, C-contiguous):

    xs (K, M, 5)  per-model states [x, y, yaw, v, omega]     Ps (K, M, 5, 5)  their covariances
    mu (K, M)     model probabilities                         x (K, 5), P (K, 5, 5)  the IMM output
    rates (M, M)  switching rate matrix Lam (rows sum to 0)
    noise (M, 4)  per model [accel_sigma, yaw_accel_sigma, lateral_sigma, speed_tau_s] (tau inf: plain CVTR)

Numba, not numpy: one tracking step of 10 tracks is a few thousand flops, but the numpy form
needs ~150 array calls per batched prediction at ~4-5 us of call overhead each; compiled code
does a track's whole step in a few microseconds. The kernels are compiled eagerly with explicit
signatures and cached on disk (`cache=True`), so importing this module is the warm-up (a process
pays compilation once per installation, then a cache load). The helpers without a signature are
compiled as part of the kernels that call them.

Numerical constants (the small-turn threshold, probability floors, the Taylor order of expm) are
arguments, passed by `imm.py` from its own constants, so the compiled cache can never
hold a stale copy of them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from schemas import geometry

_F8_1 = "float64[::1]"
_F8_2 = "float64[:, ::1]"
_F8_3 = "float64[:, :, ::1]"
_F8_4 = "float64[:, :, :, ::1]"

# ----------------------------------------------------------------------------------------------
# Scalar and small-matrix helpers
# ----------------------------------------------------------------------------------------------


# The one wrap to (-pi, pi] (`schemas.geometry.wrap_angle`, written for numba), compiled here.
wrap_angle = njit("float64(float64)", cache=True)(geometry.wrap_angle)


@njit(cache=True)
def _matmul(A, B, out):  # pragma: no cover - compiled
    """out (n, p) = A (n, m) @ B (m, p)."""
    n, m = A.shape
    p = B.shape[1]
    for i in range(n):
        for j in range(p):
            s = 0.0
            for q in range(m):
                s += A[i, q] * B[q, j]
            out[i, j] = s


@njit(cache=True)
def _expm_small(A, order, E):  # pragma: no cover - compiled
    """E (M, M) = expm(A (M, M)) by scaling and squaring of the Taylor series (the specification's `_expm_small`).

    expm(A) = (sum_{k<=n} (A / 2^s)^k / k!)^(2^s), n = order, with s such that ||A||_1 / 2^s <= 1/2
    (||A||_1 the largest column sum of |A|).
    """
    M = A.shape[0]
    norm = 0.0
    for j in range(M):
        col = 0.0
        for i in range(M):
            col += abs(A[i, j])
        norm = max(norm, col)
    s = 0
    if norm > 0.5:
        s = max(0, int(math.ceil(math.log2(norm / 0.5))))
    scale = 2.0**s
    B = np.empty((M, M))
    term = np.zeros((M, M))
    tmp = np.empty((M, M))
    for i in range(M):
        for j in range(M):
            B[i, j] = A[i, j] / scale
            E[i, j] = 0.0
        E[i, i] = 1.0
        term[i, i] = 1.0
    for k in range(1, order + 1):
        # term <- term B / k;  E <- E + term
        _matmul(term, B, tmp)
        for i in range(M):
            for j in range(M):
                term[i, j] = tmp[i, j] / k
                E[i, j] = E[i, j] + term[i, j]
    for _ in range(s):
        # E <- E E
        _matmul(E, E, tmp)
        E[:, :] = tmp


@njit(f"void({_F8_2}, float64, int64, {_F8_2})", cache=True)
def transition_matrix(rates, dt, order, Pi):  # pragma: no cover - compiled
    """Pi (M, M) = expm(Lam |dt|) for the rate matrix rates (M, M) (the specification's `transition_matrix`).

    Two models in closed form: a = Lam_01, b = Lam_10, s = a + b, e = exp(-s |dt|),
    Pi = [[b + a e, a - a e], [b - b e, a + b e]] / s  (Pi = I if s <= 0);
    more models: `_expm_small(Lam |dt|)` with Taylor order `order`.
    """
    M = rates.shape[0]
    T = abs(dt)
    if M == 2:
        a, b = rates[0, 1], rates[1, 0]
        s = a + b
        if s <= 0.0:
            Pi[0, 0], Pi[0, 1], Pi[1, 0], Pi[1, 1] = 1.0, 0.0, 0.0, 1.0
            return
        e = math.exp(-s * T)
        Pi[0, 0] = (b + a * e) / s
        Pi[0, 1] = (a - a * e) / s
        Pi[1, 0] = (b - b * e) / s
        Pi[1, 1] = (a + b * e) / s
        return
    A = np.empty((M, M))
    for i in range(M):
        for j in range(M):
            A[i, j] = rates[i, j] * T
    _expm_small(A, order, Pi)


@njit(cache=True)
def _argmax(w):  # pragma: no cover - compiled
    """Index of the first largest entry of w (M,) (np.argmax)."""
    best = 0
    for i in range(1, w.shape[0]):
        if w[i] > w[best]:
            best = i
    return best


@njit(cache=True)
def _combine_one(xs, Ps, w, x, P, d):  # pragma: no cover - compiled
    """One track's IMM combination (the specification's `combine`): xs (M, 5), Ps (M, 5, 5),
    w (M,) (sum 1) -> x (5,), P (5, 5) (d (5,) scratch).

    x = ref + sum_i w_i wrap(x_i - ref) on the yaw (ref: the yaw of the heaviest model, result
    wrapped), plain weighted mean elsewhere;
    P = sum_i w_i (P_i + d_i d_i^T), d_i = x_i - x (yaw wrapped);  P <- (P + P^T) / 2.
    """
    M = xs.shape[0]
    ref = xs[_argmax(w), 2]
    for a in range(5):
        x[a] = 0.0
    for i in range(M):
        for a in range(5):
            di = wrap_angle(xs[i, 2] - ref) if a == 2 else xs[i, a]
            x[a] += w[i] * di
    x[2] = wrap_angle(x[2] + ref)
    for a in range(5):
        for b in range(5):
            P[a, b] = 0.0
    for i in range(M):
        for a in range(5):
            d[a] = xs[i, a] - x[a]
        d[2] = wrap_angle(d[2])
        for a in range(5):
            for b in range(5):
                P[a, b] += w[i] * (Ps[i, a, b] + d[a] * d[b])
    _symmetrize(P)


@njit(cache=True)
def _symmetrize(P):  # pragma: no cover - compiled
    """P <- (P + P^T) / 2 (in place, square P)."""
    n = P.shape[0]
    for a in range(n):
        for b in range(a + 1, n):
            s = 0.5 * (P[a, b] + P[b, a])
            P[a, b] = s
            P[b, a] = s


# ----------------------------------------------------------------------------------------------
# Motion models (ekf.py)
# ----------------------------------------------------------------------------------------------


@njit(cache=True)
def _model_step(x, c0, s0, T, tau, small_turn, x1, F):  # pragma: no cover - compiled
    """The CVTR step (tau = inf) or the damped step (tau finite) of x (5,) over T, and its Jacobian:
    x1 (5,), F (5, 5) (the spec's `cvtr_step_and_jacobian`, `damped_step`); c0, s0 = cos, sin of x's yaw.

    Damped: g = e^{-T/tau}, T_e = tau (1 - g); CVTR: g = 1, T_e = T. Over T_e:
        yaw' = yaw + omega T_e,  x' = x + v A,  y' = y + v B,  v' = v g,  omega' = omega g,
        A = (sin(yaw + omega T_e) - sin yaw) / omega,  B = (cos yaw - cos(yaw + omega T_e)) / omega,
        dA/domega = (T_e cos yaw' - A) / omega,  dB/domega = (T_e sin yaw' - B) / omega;
    |omega T_e| < small_turn: the series
        A = T_e cos yaw - (omega T_e^2 / 2) sin yaw - (omega^2 T_e^3 / 6) cos yaw,
        B = T_e sin yaw + (omega T_e^2 / 2) cos yaw - (omega^2 T_e^3 / 6) sin yaw,
        dA/domega = -(T_e^2 / 2) sin yaw - (omega T_e^3 / 3) cos yaw,
        dB/domega =  (T_e^2 / 2) cos yaw - (omega T_e^3 / 3) sin yaw.
    F = I except dx'/dyaw = -v B, dx'/dv = A, dx'/domega = v dA/domega, dy'/dyaw = v A,
    dy'/dv = B, dy'/domega = v dB/domega, dyaw'/domega = T_e, dv'/dv = domega'/domega = g.
    """
    if math.isfinite(tau):
        g = math.exp(-T / tau)
        Te = tau * (1.0 - g)
    else:
        g = 1.0
        Te = T
    yaw, v, w = x[2], x[3], x[4]
    if abs(w * Te) < small_turn:
        T2 = Te * Te
        T3 = Te * Te * Te
        A = Te * c0 - 0.5 * w * T2 * s0 - w * w * T3 / 6.0 * c0
        B = Te * s0 + 0.5 * w * T2 * c0 - w * w * T3 / 6.0 * s0
        dA = -0.5 * T2 * s0 - w * T3 / 3.0 * c0
        dB = 0.5 * T2 * c0 - w * T3 / 3.0 * s0
    else:
        yaw1 = yaw + w * Te
        c1, s1 = math.cos(yaw1), math.sin(yaw1)
        A = (s1 - s0) / w
        B = (c0 - c1) / w
        dA = (Te * c1 - A) / w
        dB = (Te * s1 - B) / w
    x1[0] = x[0] + v * A
    x1[1] = x[1] + v * B
    x1[2] = wrap_angle(yaw + w * Te)
    x1[3] = v * g
    x1[4] = w * g
    for a in range(5):
        for b in range(5):
            F[a, b] = 0.0
        F[a, a] = 1.0
    F[0, 2] = -v * B
    F[0, 3] = A
    F[0, 4] = v * dA
    F[1, 2] = v * A
    F[1, 3] = B
    F[1, 4] = v * dB
    F[2, 4] = Te
    F[3, 3] = g
    F[4, 4] = g


@njit(cache=True)
def _process_noise(c, s, dt, sa, sw, sl, Q):  # pragma: no cover - compiled
    """Discretised process noise Q (5, 5) at heading yaw (c, s = cos yaw, sin yaw) over T = |dt|
    (the spec's `process_noise`).

    q_a = sa^2, q_alpha = sw^2, q_l = sl^2, e = (cos yaw, sin yaw), n = (-sin yaw, cos yaw):
        Q_pos = q_a T^3/3 e e^T + q_l T n n^T,  Q_pos,v = q_a T^2/2 e,  Q_v = q_a T,
        Q_yaw = q_alpha T^3/3,  Q_yaw,omega = q_alpha T^2/2,  Q_omega = q_alpha T,  0 elsewhere.
    """
    T = abs(dt)
    qa, qw, ql = sa**2, sw**2, sl**2
    e0, e1 = c, s
    n0, n1 = -s, c
    T2 = T * T
    T3 = T * T * T
    for a in range(5):
        for b in range(5):
            Q[a, b] = 0.0
    ka = qa * T3 / 3.0
    kl = ql * T
    Q[0, 0] = ka * e0 * e0 + kl * n0 * n0
    Q[0, 1] = ka * e0 * e1 + kl * n0 * n1
    Q[1, 0] = ka * e1 * e0 + kl * n1 * n0
    Q[1, 1] = ka * e1 * e1 + kl * n1 * n1
    kv = qa * T2 / 2.0
    Q[0, 3] = kv * e0
    Q[1, 3] = kv * e1
    Q[3, 0] = Q[0, 3]
    Q[3, 1] = Q[1, 3]
    Q[3, 3] = qa * T
    Q[2, 2] = qw * T3 / 3.0
    Q[2, 4] = qw * T2 / 2.0
    Q[4, 2] = Q[2, 4]
    Q[4, 4] = qw * T


# ----------------------------------------------------------------------------------------------
# IMM kernels
# ----------------------------------------------------------------------------------------------


@njit(f"void({_F8_3}, {_F8_4}, {_F8_2}, float64, {_F8_2}, {_F8_2}, float64, float64, int64, "
      f"{_F8_3}, {_F8_4}, {_F8_2}, {_F8_2}, {_F8_3})", cache=True)
def imm_predict(xs, Ps, mu, dt, rates, noise, small_turn, c_floor, expm_order,
                out_xs, out_Ps, out_c, out_x, out_P):  # pragma: no cover - compiled
    """Mix, predict every model by dt, combine (the specification's `predict_batch` + `combine_batch`).

    xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M), rates (M, M), noise (M, 4) ->
    out_xs (K, M, 5), out_Ps (K, M, 5, 5), out_c (K, M) predicted model probabilities,
    out_x (K, 5), out_P (K, 5, 5) their combination. Per track:

        Pi = expm(Lam |dt|),  c_j = max(sum_i Pi_ij mu_i, c_floor),  w_ij = mu_i Pi_ij / c_j  (mu_i|j),
        x0_j = ref_j + sum_i w_ij wrap(x_i - ref_j) (yaw; ref_j the yaw of the heaviest i; else the plain mean),
        P0_j = sum_i w_ij P_i + sum_i w_ij d_ij d_ij^T,  d_ij = x_i - x0_j (yaw wrapped),  symmetrised,
        x_j' = f_j(x0_j, dt),  P_j' = F_j P0_j F_j^T + Q_j(x0_j, dt),  symmetrised,
        c <- c / sum_j c_j,  (x, P) = combine(x', P', c).
    """
    K, M = mu.shape
    Pi = np.empty((M, M))
    transition_matrix(rates, dt, expm_order, Pi)
    c = np.empty(M)
    w = np.empty((M, M))
    col = np.empty(M)
    x0 = np.empty(5)
    P0 = np.empty((5, 5))
    dd = np.empty(5)
    F = np.empty((5, 5))
    FP = np.empty((5, 5))
    Q = np.empty((5, 5))
    for k in range(K):
        # c_j = max(sum_i mu_i Pi_ij, c_floor)
        for j in range(M):
            s = 0.0
            for i in range(M):
                s += mu[k, i] * Pi[i, j]
            c[j] = max(s, c_floor)
        # w_ij = mu_i Pi_ij / c_j
        for i in range(M):
            for j in range(M):
                w[i, j] = mu[k, i] * Pi[i, j] / c[j]
        for j in range(M):
            # mixed initial condition of model j
            for i in range(M):
                col[i] = w[i, j]
            _combine_one(xs[k], Ps[k], col, x0, P0, dd)  # the same combination, weights w[:, j]
            # prediction of model j: x' = f(x0), P' = F P0 F^T + Q(x0)
            c0, s0 = math.cos(x0[2]), math.sin(x0[2])
            _model_step(x0, c0, s0, dt, noise[j, 3], small_turn, out_xs[k, j], F)
            _process_noise(c0, s0, dt, noise[j, 0], noise[j, 1], noise[j, 2], Q)
            _matmul(F, P0, FP)
            Pj = out_Ps[k, j]
            for a in range(5):
                for b in range(5):
                    s = 0.0
                    for q in range(5):
                        s += FP[a, q] * F[b, q]
                    Pj[a, b] = s + Q[a, b]
            _symmetrize(Pj)
        s = 0.0
        for j in range(M):
            s += c[j]
        for j in range(M):
            out_c[k, j] = c[j] / s
        _combine_one(out_xs[k], out_Ps[k], out_c[k], out_x[k], out_P[k], dd)


@njit(cache=True)
def _inv3_sym(S, Si):  # pragma: no cover - compiled
    """Si (3, 3) = S^-1 of a symmetric 3x3 S by the adjugate, Si = adj(S) / det S; returns det S."""
    c00 = S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1]
    c01 = S[1, 2] * S[2, 0] - S[1, 0] * S[2, 2]
    c02 = S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]
    c11 = S[0, 0] * S[2, 2] - S[0, 2] * S[2, 0]
    c12 = S[0, 1] * S[2, 0] - S[0, 0] * S[2, 1]
    c22 = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    det = S[0, 0] * c00 + S[0, 1] * c01 + S[0, 2] * c02
    Si[0, 0] = c00 / det
    Si[0, 1] = Si[1, 0] = c01 / det
    Si[0, 2] = Si[2, 0] = c02 / det
    Si[1, 1] = c11 / det
    Si[1, 2] = Si[2, 1] = c12 / det
    Si[2, 2] = c22 / det
    return det


# Scratch layout of `_update_track`: one float64 array of UPDATE_SCRATCH_SIZE entries, allocated
# once per kernel call and reused for every track and model; each block is (offset, length) and
# is viewed in the shape given (row-major). NX = 5 state entries [x, y, yaw, v, omega], NZ = 3
# measured ones [x, y, yaw] (H = [I_3 0]).
NX, NZ = 5, 3
SC_NU, SC_NU_LEN = 0, NZ                           # nu = z - H x, the innovation (NZ,)
SC_S, SC_S_LEN = SC_NU + SC_NU_LEN, NZ * NZ        # S = H P H^T + R (NZ, NZ)
SC_SI, SC_SI_LEN = SC_S + SC_S_LEN, NZ * NZ        # S^-1 (NZ, NZ)
SC_K, SC_K_LEN = SC_SI + SC_SI_LEN, NX * NZ        # the gain K = P H^T S^-1 (NX, NZ)
SC_IKH, SC_IKH_LEN = SC_K + SC_K_LEN, NX * NX      # I - K H (NX, NX)
SC_KR, SC_KR_LEN = SC_IKH + SC_IKH_LEN, NX * NZ    # K R (NX, NZ)
UPDATE_SCRATCH_SIZE = SC_KR + SC_KR_LEN            # 76
# after the model loop, `_combine_one`'s difference vector d (NX,) reuses the front of the array
SC_COMBINE_D, SC_COMBINE_D_LEN = 0, NX


@njit(cache=True)
def _update_track(xs, Ps, c, z, R, mu_floor, out_xs, out_Ps, out_mu, out_x, out_P, out_nis,
                  sc):  # pragma: no cover - compiled
    """One track's IMM update (see `imm_update`): xs (M, 5), Ps (M, 5, 5), c (M,), z (M, 3) per model,
    R (3, 3) -> out_xs (M, 5), out_Ps (M, 5, 5), out_mu (M,), out_x (5,), out_P (5, 5), out_nis (M,);
    sc (>= UPDATE_SCRATCH_SIZE,) scratch (its layout: the SC_* blocks above)."""
    M = c.shape[0]
    nu = sc[SC_NU:SC_NU + SC_NU_LEN]
    S = sc[SC_S:SC_S + SC_S_LEN].reshape((NZ, NZ))
    Si = sc[SC_SI:SC_SI + SC_SI_LEN].reshape((NZ, NZ))
    G = sc[SC_K:SC_K + SC_K_LEN].reshape((NX, NZ))  # the gain K
    IKH = sc[SC_IKH:SC_IKH + SC_IKH_LEN].reshape((NX, NX))
    GR = sc[SC_KR:SC_KR + SC_KR_LEN].reshape((NX, NZ))
    T = np.empty((NX, NX))
    logl = np.empty(M)
    for j in range(M):
        x = xs[j]
        P = Ps[j]
        # nu = z - H x, yaw wrapped
        for a in range(3):
            nu[a] = z[j, a] - x[a]
        nu[2] = wrap_angle(nu[2])
        # S = H P H^T + R, symmetrised
        for a in range(3):
            for b in range(3):
                S[a, b] = P[a, b] + R[a, b]
        _symmetrize(S)
        det = _inv3_sym(S, Si)
        # K = P H^T S^-1 (P H^T = the first three columns of P)
        for a in range(5):
            for b in range(3):
                s = 0.0
                for q in range(3):
                    s += P[a, q] * Si[q, b]
                G[a, b] = s
        # x+ = x + K nu, yaw wrapped
        x1 = out_xs[j]
        for a in range(5):
            s = 0.0
            for b in range(3):
                s += G[a, b] * nu[b]
            x1[a] = x[a] + s
        x1[2] = wrap_angle(x1[2])
        # P+ = (I - K H) P (I - K H)^T + K R K^T, symmetrised
        for a in range(5):
            for b in range(5):
                IKH[a, b] = 1.0 if a == b else 0.0
            for b in range(3):
                IKH[a, b] -= G[a, b]
        _matmul(IKH, P, T)
        _matmul(G, R, GR)
        P1 = out_Ps[j]
        for a in range(5):
            for b in range(5):
                s = 0.0
                for q in range(5):
                    s += T[a, q] * IKH[b, q]
                r = 0.0
                for q in range(3):
                    r += GR[a, q] * G[b, q]
                P1[a, b] = s + r
        _symmetrize(P1)
        # nis = nu^T S^-1 nu;  l_j = -(nis + ln det S) / 2
        nis = 0.0
        for a in range(3):
            for b in range(3):
                nis += nu[a] * Si[a, b] * nu[b]
        out_nis[j] = nis
        logl[j] = -0.5 * (nis + math.log(det))
    # mu_j ~ c_j exp(l_j - max l), normalised, floored, normalised
    lmax = logl[0]
    for j in range(1, M):
        lmax = max(lmax, logl[j])
    s = 0.0
    for j in range(M):
        out_mu[j] = c[j] * math.exp(logl[j] - lmax)
        s += out_mu[j]
    s2 = 0.0
    for j in range(M):
        out_mu[j] = max(out_mu[j] / s, mu_floor)
        s2 += out_mu[j]
    for j in range(M):
        out_mu[j] = out_mu[j] / s2
    _combine_one(out_xs, out_Ps, out_mu, out_x, out_P, sc[SC_COMBINE_D:SC_COMBINE_D + SC_COMBINE_D_LEN])


@njit(f"void({_F8_3}, {_F8_4}, {_F8_2}, {_F8_3}, {_F8_3}, float64, "
      f"{_F8_3}, {_F8_4}, {_F8_2}, {_F8_2}, {_F8_3}, {_F8_2})", cache=True)
def imm_update(xs, Ps, c, z, R, mu_floor, out_xs, out_Ps, out_mu, out_x, out_P,
               out_nis):  # pragma: no cover - compiled
    """EKF update of every model with [x, y, yaw] measurements, model probabilities, combination
    (the specification's `update_batch` + `combine_batch`).

    xs (K, M, 5), Ps (K, M, 5, 5), c (K, M) predicted model probabilities, z (K, M, 3) per model
    (a position-only row: the model's own yaw and R_yaw huge), R (K, 3, 3) ->
    out_xs (K, M, 5), out_Ps (K, M, 5, 5), out_mu (K, M), out_x (K, 5), out_P (K, 5, 5),
    out_nis (K, M) the gating quantity nu^T S^-1 nu. Per track and model (H = [I_3 0]):

        nu = z - H x (yaw wrapped),  S = H P H^T + R (symmetrised),  K = P H^T S^-1,
        x+ = x + K nu (yaw wrapped),  P+ = (I - K H) P (I - K H)^T + K R K^T (Joseph, symmetrised),
        nis = nu^T S^-1 nu,  l_j = -(nis_j + ln det S_j) / 2,
        mu_j ~ c_j exp(l_j - max_k l_k),  normalised, floored at mu_floor, normalised again;
    then (x, P) = combine(x+, P+, mu).
    """
    sc = np.empty(UPDATE_SCRATCH_SIZE)
    for k in range(c.shape[0]):
        _update_track(xs[k], Ps[k], c[k], z[k], R[k], mu_floor, out_xs[k], out_Ps[k], out_mu[k],
                      out_x[k], out_P[k], out_nis[k], sc)


@njit(f"void({_F8_3}, {_F8_4}, {_F8_2}, {_F8_2}, {_F8_3}, {_F8_1}, {_F8_1}, int64[::1], boolean[::1], "
      f"float64, float64, {_F8_3}, {_F8_4}, {_F8_2}, {_F8_2}, {_F8_3}, {_F8_2})", cache=True)
def imm_update_detections(xs, Ps, c, pos, pos_cov, yaw, yaw_var, rows, use_yaw, no_yaw_var, mu_floor,
                          out_xs, out_Ps, out_mu, out_x, out_P, out_nis):  # pragma: no cover - compiled
    """`imm_update` of K tracks with the detections rows (K,) of a detection set
    pos (D, 2), pos_cov (D, 2, 2), yaw (D,), yaw_var (D,) (the tracker's measurement model):

        z_kj = [pos_d, yaw_d],            R_k = blockdiag(pos_cov_d, yaw_var_d)   if use_yaw[k],
        z_kj = [pos_d, yaw of model j],   R_k = blockdiag(pos_cov_d, no_yaw_var)  otherwise
    (d = rows[k]; position only: zero yaw innovation in every model, no yaw information).
    Outputs as `imm_update`.
    """
    K, M = c.shape
    sc = np.empty(UPDATE_SCRATCH_SIZE)
    z = np.empty((M, 3))
    R = np.zeros((3, 3))
    for k in range(K):
        d = rows[k]
        for a in range(2):
            for b in range(2):
                R[a, b] = pos_cov[d, a, b]
        R[2, 2] = yaw_var[d] if use_yaw[k] else no_yaw_var
        for j in range(M):
            z[j, 0] = pos[d, 0]
            z[j, 1] = pos[d, 1]
            z[j, 2] = yaw[d] if use_yaw[k] else xs[k, j, 2]
        _update_track(xs[k], Ps[k], c[k], z, R, mu_floor, out_xs[k], out_Ps[k], out_mu[k],
                      out_x[k], out_P[k], out_nis[k], sc)


@njit(f"void({_F8_3}, {_F8_4}, {_F8_2}, {_F8_2}, {_F8_3})", cache=True)
def imm_combine(xs, Ps, mu, out_x, out_P):  # pragma: no cover - compiled
    """The IMM output of K tracks (the specification's `combine_batch`): xs (K, M, 5), Ps (K, M, 5, 5),
    mu (K, M) -> out_x (K, 5), out_P (K, 5, 5) (see `_combine_one`)."""
    d = np.empty(5)
    for k in range(mu.shape[0]):
        _combine_one(xs[k], Ps[k], mu[k], out_x[k], out_P[k], d)


# ----------------------------------------------------------------------------------------------
# Measurement gating
# ----------------------------------------------------------------------------------------------

YAW_NONE, YAW_WITHIN, YAW_BEYOND = 0, 1, 2  # `yaw_gate` outcomes


@njit(f"void({_F8_2}, {_F8_3}, int64[::1], {_F8_1}, {_F8_1}, boolean[::1], int64[::1], float64, {_F8_1}, "
      f"int64[::1])", cache=True, error_model="numpy")
def yaw_gate(x, P, rows, yaw, yaw_var, yaw_valid, cols, gate_chi2, nu, state):  # pragma: no cover - compiled
    """The yaw gate of k (track, detection) pairs (the tracker's `_yaw_usable`): pair n is track
    rows[n] of x (K, 5), P (K, 5, 5) and detection cols[n] of yaw (D,), yaw_var (D,), yaw_valid (D,):

        nu_n = wrap(yaw_d - x_yaw),  state_n = YAW_WITHIN if nu_n^2 / (P_yaw,yaw + yaw_var_d) <= gate_chi2
                                           else YAW_BEYOND  (a zero variance divides to inf / NaN: beyond),

    and state_n = YAW_NONE, nu_n = 0 where the detection has no valid yaw. -> nu (k,), state (k,).
    """
    for n in range(rows.shape[0]):
        r, d = rows[n], cols[n]
        if not yaw_valid[d]:
            nu[n] = 0.0
            state[n] = YAW_NONE
            continue
        v = wrap_angle(yaw[d] - x[r, 2])
        nu[n] = v
        state[n] = YAW_WITHIN if v * v / (P[r, 2, 2] + yaw_var[d]) <= gate_chi2 else YAW_BEYOND
