"""Compiled (numba) candidate search of the pose MLE's start (`mle.initial_pose`, step 2-3).

For every person p, yaw psi_k and body shape g the candidate skeleton is built and scored
exactly as its numpy specification (tests/reference/start_kernel_spec.py) does by broadcasting over
(P, Y, G, 17, 3); here one candidate at a time, so nothing of size P x Y x G x 17 x 3 is
materialised (numpy spent most of its time in reductions over the length-2/3 axes of those
arrays).

    target_j = c_p + H_p Rot(psi_k) T_g,j (horizontal),  z_j = H_p T_g,j,z
    view point along the ray:  x = mu + tau d,  tau = clip(-((mu_xy - target_j) . d_xy) / max(|d_xy|^2, 1e-6), -3, 3)
    candidate joint = mean of the valid views' points (else the LiDAR mean, else the template)
    limbs: each observed child moved along its fused ray m + tau d to |x - parent| = l
           (tau = -b +- sqrt(max(b^2 - c, 0)), the root nearer the current tau, clipped to [-1, 1])
    score = sum_j (x_j - m_j)^T A_j (x_j - m_j) [observed j] + sum_b w_b (|x_a - x_b| - l_b)^2
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def best_candidates(cen, st, tmpl, cs, sn, view_mean, ray, view_valid, view_person, wsum, lidar_mean, lidar_use,
                    m, axis, obs, A, bone_ratio, ia, ib, bone_w, step_child, step_parent, step_bone, step_ptr
                    ):  # pragma: no cover - compiled
    """-> start (P, 17, 3): each person's lowest-score candidate (first on ties, order k * G + g).

    cen (P, 2), st (P,) statures, tmpl (G, 17, 3), cs / sn (Y,) cos / sin of the yaws,
    view_mean (V, 17, 3), ray (V, 17, 3) unit ray axes, view_valid (V, 17), view_person (V,),
    wsum (P, 17) valid views per joint, lidar_mean (P, 17, 3) with lidar_use (P, 17) (LiDAR mean
    where no view saw the joint), m (P, 17, 3) fused means, axis (P, 17, 3) fused ray axes,
    obs (P, 17), A (P, 17, 3, 3), bone_ratio (B,), ia / ib (B,), bone_w (P, B) = 1 / s_b^2,
    limb steps: step_ptr (S + 1,) ranges of step_child / step_parent / step_bone.
    """
    P, nj = m.shape[0], m.shape[1]
    G, Y = tmpl.shape[0], cs.shape[0]
    V = view_mean.shape[0]
    nb = ia.shape[0]
    out = np.zeros((P, nj, 3))
    cand = np.empty((nj, 3))
    acc = np.empty((nj, 3))
    for p in range(P):
        best = np.inf
        H = st[p]
        for k in range(Y):
            for g in range(G):
                for j in range(nj):
                    ox = cs[k] * tmpl[g, j, 0] - sn[k] * tmpl[g, j, 1]
                    oy = sn[k] * tmpl[g, j, 0] + cs[k] * tmpl[g, j, 1]
                    cand[j, 0] = cen[p, 0] + H * ox
                    cand[j, 1] = cen[p, 1] + H * oy
                    cand[j, 2] = H * tmpl[g, j, 2]
                    acc[j, 0] = 0.0
                    acc[j, 1] = 0.0
                    acc[j, 2] = 0.0
                for v in range(V):
                    if view_person[v] != p:
                        continue
                    for j in range(nj):
                        if not view_valid[v, j]:
                            continue
                        dx, dy = ray[v, j, 0], ray[v, j, 1]
                        den = max(dx * dx + dy * dy, 1e-6)
                        rx, ry = view_mean[v, j, 0] - cand[j, 0], view_mean[v, j, 1] - cand[j, 1]
                        tau = min(max(-(rx * dx + ry * dy) / den, -3.0), 3.0)
                        for q in range(3):
                            acc[j, q] += view_mean[v, j, q] + tau * ray[v, j, q]
                for j in range(nj):
                    if wsum[p, j] > 0:
                        for q in range(3):
                            cand[j, q] = acc[j, q] / wsum[p, j]
                    elif lidar_use[p, j]:
                        for q in range(3):
                            cand[j, q] = lidar_mean[p, j, q]
                # limbs outwards, step by step (a step's parents are never its own children)
                for s in range(step_ptr.shape[0] - 1):
                    for t in range(step_ptr[s], step_ptr[s + 1]):
                        c, pa = step_child[t], step_parent[t]
                        if not obs[p, c]:
                            continue
                        ll = H * bone_ratio[step_bone[t]]
                        bb, cc, tn = 0.0, -ll * ll, 0.0
                        for q in range(3):
                            rel = m[p, c, q] - cand[pa, q]
                            bb += axis[p, c, q] * rel
                            cc += rel * rel
                            tn += (cand[c, q] - m[p, c, q]) * axis[p, c, q]
                        sq = np.sqrt(max(bb * bb - cc, 0.0))
                        t1, t2 = -bb + sq, -bb - sq
                        tau = t1 if abs(t1 - tn) < abs(t2 - tn) else t2
                        tau = min(max(tau, -1.0), 1.0)
                        for q in range(3):
                            cand[c, q] = m[p, c, q] + tau * axis[p, c, q]
                # score
                total = 0.0
                for j in range(nj):
                    if not obs[p, j]:
                        continue
                    e0, e1, e2 = cand[j, 0] - m[p, j, 0], cand[j, 1] - m[p, j, 1], cand[j, 2] - m[p, j, 2]
                    total += (e0 * (A[p, j, 0, 0] * e0 + A[p, j, 0, 1] * e1 + A[p, j, 0, 2] * e2)
                              + e1 * (A[p, j, 1, 0] * e0 + A[p, j, 1, 1] * e1 + A[p, j, 1, 2] * e2)
                              + e2 * (A[p, j, 2, 0] * e0 + A[p, j, 2, 1] * e1 + A[p, j, 2, 2] * e2))
                for b in range(nb):
                    a_, b_ = ia[b], ib[b]
                    d0, d1, d2 = cand[a_, 0] - cand[b_, 0], cand[a_, 1] - cand[b_, 1], cand[a_, 2] - cand[b_, 2]
                    r = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - H * bone_ratio[b]
                    total += bone_w[p, b] * r * r
                if total < best:
                    best = total
                    out[p, :, :] = cand
    return out
