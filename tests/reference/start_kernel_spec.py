"""Numpy specification of `edge_node.pose.start_kernel.best_candidates` (steps 2-3 of
`mle.initial_pose`): every (person, yaw, body shape) candidate at once by broadcasting over
(P, Y, G, 17, 3), where the kernel builds and scores one candidate at a time. Test-only.
"""

from __future__ import annotations

import numpy as np

from edge_node.pose.anthropometry import BONE_RATIO
from edge_node.pose.mle import _IA, _IB, _LIMB_STEPS, _TEMPLATES, NJ, _yaws


def project_limbs(cand: np.ndarray, m: np.ndarray, axis: np.ndarray, obs: np.ndarray, stature: np.ndarray):
    """Make the tree bones of start candidates (P, ..., 17, 3) their expected length by moving
    each observed child joint (right shoulder / hip / eyes, then elbows / knees / ears, then
    wrists / ankles) along its fused ray x = m + tau d to
    the sphere |x - parent| = l (tau = -b +- sqrt(b^2 - c), b = d.(m - parent),
    c = |m - parent|^2 - l^2; the root nearer the candidate's own tau, -b if none)."""
    extra = cand.ndim - 3
    shp = (cand.shape[0],) + (1,) * extra
    out = cand.copy()
    for child, parent, bidx in _LIMB_STEPS:
        k = child.size
        l = stature.reshape(shp + (1,)) * BONE_RATIO[bidx]  # (P, ..., k)
        mc = m[:, child].reshape((m.shape[0],) + (1,) * extra + (k, 3))
        dc = axis[:, child].reshape(mc.shape)
        pp = out[..., parent, :]
        rel = mc - pp
        b = np.vecdot(dc, rel)
        c = np.vecdot(rel, rel) - l * l
        disc = b * b - c
        sq = np.sqrt(np.maximum(disc, 0.0))
        tau_now = np.vecdot(out[..., child, :] - mc, dc)
        t1, t2 = -b + sq, -b - sq
        tau = np.where(np.abs(t1 - tau_now) < np.abs(t2 - tau_now), t1, t2)
        tau = np.clip(tau, -1.0, 1.0)
        moved = mc + tau[..., None] * dc
        ok = obs[:, child].reshape(shp + (k,))
        out[..., child, :] = np.where(ok[..., None], moved, out[..., child, :])
    return out


def best_candidates(cen, st, view_mean, d, view_valid, view_person, wsum, lm, lv, m, axis, obs, A, w,
                    n_yaw) -> np.ndarray:
    """Steps 2-3 of `initial_pose` with numpy broadcasting over (P, Y, G, 17, 3) (the specification
    of `start_kernel.best_candidates`, with the arguments of `mle._best_candidate_compiled`).
    cen (P, 2), st (P,), view_* (V, ...), d (V, 17, 3) ray axes,
    wsum (P, 17) valid views per joint, lm / lv (P, 17, 3) / (P, 17) LiDAR means used where no view
    saw the joint, m / axis (P, 17, 3) fused means and ray axes, obs (P, 17), A (P, 17, 3, 3),
    w (P, B) bone weights -> start (P, 17, 3)."""
    p, v = m.shape[0], view_mean.shape[0]
    seen = wsum > 0
    wv = view_valid.astype(float)
    onehot = np.zeros((p, v))
    onehot[view_person, np.arange(v)] = 1.0
    tmpl = _TEMPLATES  # (G, 17, 3)
    cs, sn = _yaws(n_yaw)
    off = np.stack(
        [cs[:, None, None] * tmpl[None, :, :, 0] - sn[:, None, None] * tmpl[None, :, :, 1],
         sn[:, None, None] * tmpl[None, :, :, 0] + cs[:, None, None] * tmpl[None, :, :, 1]],
        -1,
    )  # (Y, G, 17, 2)
    target = cen[:, None, None, None, :] + st[:, None, None, None, None] * off[None]  # (P, Y, G, 17, 2)
    tz = st[:, None, None, None] * tmpl[None, None, :, :, 2]  # (P, 1, G, 17)
    cand = np.concatenate([target, np.broadcast_to(tz, target.shape[:-1])[..., None]], -1)
    if v:
        dxy = d[..., :2]
        den = np.maximum(np.einsum("vjk,vjk->vj", dxy, dxy), 1e-6)
        rel = view_mean[:, None, None, :, :2] - target[view_person]  # (V, Y, G, 17, 2)
        tau = np.clip(-np.einsum("vygjk,vjk->vygj", rel, dxy) / den[:, None, None], -3.0, 3.0)
        pt = view_mean[:, None, None] + tau[..., None] * d[:, None, None]  # (V, Y, G, 17, 3)
        acc = (onehot @ (pt * wv[:, None, None, :, None]).reshape(v, -1)).reshape((p,) + pt.shape[1:])
        avg = acc / np.maximum(wsum, 1e-300)[:, None, None, :, None]
        cand = np.where(seen[:, None, None, :, None], avg, cand)
    cand = np.where(lv[:, None, None, :, None], lm[:, None, None], cand)
    cand = project_limbs(cand, m, axis, obs, st)
    # eq.-7 cost of every candidate
    A = np.where(obs[..., None, None], A, 0.0)
    e = cand - m[:, None, None]
    data = np.sum(e * np.matmul(A[:, None, None], e[..., None])[..., 0], axis=(-1, -2))
    bl = st[:, None] * BONE_RATIO[None]
    dd = cand[..., _IA, :] - cand[..., _IB, :]
    r = np.sqrt(np.sum(dd * dd, -1)) - bl[:, None, None]
    total = data + np.einsum("pb,pygb->pyg", w, r * r)
    best = np.argmin(total.reshape(p, -1), axis=1)
    flat = cand.reshape(p, -1, NJ, 3)
    return flat[np.arange(p), best].copy()
