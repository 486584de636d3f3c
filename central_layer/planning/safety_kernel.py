"""Compiled (numba) kernel of the braking-safe filter's check (`central_layer.planning.safety`).

The same mathematics as the numpy specification tests/reference/safety_kernel_spec.py, candidate
by candidate, stopping at the first safe one: numpy needs ~70 small array calls per check
(~0.5 ms), compiled loops a few tens of microseconds. Compiled eagerly with an explicit signature
and cached on disk (`cache=True`): importing this module is the warm-up.

Arrays are float64 and C-contiguous; C candidates, H people, K+1 grid times tau_k = k dt.
"""

from __future__ import annotations

import math

from numba import njit

# params layout of `first_safe`
P_LF, P_LR, P_HALF_L, P_HALF_W, P_RH, P_MARGIN, P_SIGMA_K, P_GROWTH, P_MAX_OMEGA, P_DT, P_STEPS, P_THOLD, \
    P_DECEL, P_STEER_EPS, P_EPS_V, P_EPS_D = range(16)
N_PARAMS = 16


@njit("int64(float64[::1], float64[::1], float64[:, ::1], float64[:, ::1], float64[::1], float64[::1], "
      "float64[::1])", cache=True)
def first_safe(pose, u_prev, cands, humans, std, params, out):  # pragma: no cover - compiled
    """Index of the first safe candidate of ``cands (C, 4)`` (C if none) for people ``humans (H, 5)``
    [x, y, yaw, v, omega] with position std ``std (H,)``; ``out (2,)`` receives the smallest clearance
    while moving and the stop time of the returned candidate (of the last one if none is safe).

    Per candidate (``safety`` module docstring): v(tau) rate-limited from v0 = max|u_prev wheels| to
    v_c = max|c wheels|, held to t_h, braking at a; sigma = int v; the CG on the arc of the unit input:
    X = X0 + |v^| sigma cos(theta0 + w^ sigma / 2) sinc(w^ sigma / 2) (Y with sin), psi = psi0 + w^ sigma;
    people by CVTR, disc r = r_h + margin + k std + g tau; unsafe: v > eps_v, d - r < 0, d < d(0) - eps_d
    with d the rectangle-border-to-centre distance.
    """
    l_f, l_r = params[P_LF], params[P_LR]
    L = l_f + l_r
    ha, hw = params[P_HALF_L], params[P_HALF_W]
    dt = params[P_DT]
    n = int(params[P_STEPS])
    th_hold, a = params[P_THOLD], params[P_DECEL]
    lim = math.pi / 2 - params[P_STEER_EPS]
    eps_v, eps_d = params[P_EPS_V], params[P_EPS_D]
    max_om = params[P_MAX_OMEGA]
    H = humans.shape[0]
    C = cands.shape[0]
    c0, s0 = math.cos(pose[2]), math.sin(pose[2])
    # d(0): the people's distance to the footprint now
    d0 = [0.0] * H
    for j in range(H):
        dx, dy = humans[j, 0] - pose[0], humans[j, 1] - pose[1]
        bx = abs(c0 * dx + s0 * dy) - ha
        by = abs(-s0 * dx + c0 * dy) - hw
        d0[j] = math.hypot(max(bx, 0.0), max(by, 0.0)) + min(max(bx, by), 0.0)
    v0 = max(abs(u_prev[0]), abs(u_prev[1]))
    for i in range(C):
        vc = max(abs(cands[i, 0]), abs(cands[i, 1]))
        if vc >= 1e-9:
            vf, vr = cands[i, 0] / vc, cands[i, 1] / vc
        else:
            vf, vr = u_prev[0] / max(v0, 1e-12), u_prev[1] / max(v0, 1e-12)
        d_f = min(max(cands[i, 2], -lim), lim)
        d_r = min(max(cands[i, 3], -lim), lim)
        beta = math.atan((l_r * math.tan(d_f) + l_f * math.tan(d_r)) / L)
        v_cg = (vf * math.cos(d_f) + vr * math.cos(d_r)) / (2.0 * math.cos(beta))
        w = (vf * math.sin(d_f) - vr * math.sin(d_r)) / L
        vx, vy = v_cg * math.cos(beta), v_cg * math.sin(beta)
        speed = math.hypot(vx, vy)
        course = math.atan2(vy, vx)
        hold = min(max(vc - v0, -a * th_hold), a * th_hold)
        vh = v0 + hold
        sig, v_prev = 0.0, v0
        unsafe = False
        nearest = math.inf
        stop = 0.0
        for k in range(n):
            tau = k * dt
            if tau <= th_hold:
                v = v0 + min(max(vc - v0, -a * tau), a * tau)
            else:
                v = max(vh - a * (tau - th_hold), 0.0)
            if k > 0:
                sig += 0.5 * dt * (v + v_prev)
            v_prev = v
            if v <= eps_v:
                continue
            stop = (k + 1) * dt if k + 1 < n else k * dt
            half = 0.5 * w * sig
            sinc = 1.0 if abs(half) < 1e-12 else math.sin(half) / half
            chord = speed * sig * sinc
            th = pose[2] + course + half
            X = pose[0] + chord * math.cos(th)
            Y = pose[1] + chord * math.sin(th)
            psi = pose[2] + 2.0 * half
            c, s = math.cos(psi), math.sin(psi)
            for j in range(H):
                x, y, yaw, vp = humans[j, 0], humans[j, 1], humans[j, 2], humans[j, 3]
                om = min(max(humans[j, 4], -max_om), max_om)
                if k == 0:
                    px, py = x, y
                elif abs(om) < 1e-6:
                    px, py = x + vp * tau * math.cos(yaw), y + vp * tau * math.sin(yaw)
                else:
                    px = x + vp / om * (math.sin(yaw + om * tau) - math.sin(yaw))
                    py = y - vp / om * (math.cos(yaw + om * tau) - math.cos(yaw))
                dx, dy = px - X, py - Y
                bx = abs(c * dx + s * dy) - ha
                by = abs(-s * dx + c * dy) - hw
                d = math.hypot(max(bx, 0.0), max(by, 0.0)) + min(max(bx, by), 0.0)
                r = params[P_RH] + params[P_MARGIN] + params[P_SIGMA_K] * std[j] + params[P_GROWTH] * tau
                cl = d - r
                if cl < nearest:
                    nearest = cl
                if cl < 0.0 and d < d0[j] - eps_d:
                    unsafe = True
            if unsafe and i < C - 1:
                break           # a slower candidate is next; the last one's figures are reported in full
        out[0] = nearest
        out[1] = stop
        if not unsafe:
            return i
    return C
