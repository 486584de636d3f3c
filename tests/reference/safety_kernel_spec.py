"""Numpy specification of `central_layer.planning.safety_kernel.first_safe` (the braking-safe
filter's check, `central_layer.planning.safety` module docstring): every candidate against every
person at once, where the kernel goes candidate by candidate and stops at the first safe one.
Test-only.
"""

from __future__ import annotations

import numpy as np

from central_layer.planning.prediction import predict_cvtr
from central_layer.planning.safety import _EPS_D, _EPS_V, BrakingSafetyFilter
from schemas.geometry import rect_point_distance


def unsafe(f: BrakingSafetyFilter, pose, u_prev, cands, humans, pos_std=None):
    """(unsafe ``(C,)``, smallest clearance while moving ``(C,)`` (inf if none), speeds ``(C, K+1)``)
    of every candidate ``(C, 4)`` of filter f (no people left out): the candidate is unsafe if at a
    grid time tau_k with v(tau_k) > eps_v the clearance d = dist(footprint, p_h) - r_h(tau_k) < 0
    while dist < dist(0) - eps_d, with r_h(tau) = r_h + margin + k sigma_h + g tau and the people's
    CVTR prediction p_h on the grid."""
    c = f.cfg
    h = np.asarray(humans, float).reshape(-1, 5)
    std = np.zeros(len(h)) if pos_std is None else np.asarray(pos_std, float).reshape(-1)
    K1 = len(f.tau)
    hp = np.concatenate([h[None, :, :3], predict_cvtr(h, K1 - 1, c.check_dt_s, c.max_omega)], 0)   # (K+1,H,3)
    radius = (f.robot.human_radius_m + c.margin_m + c.sigma_k * std)[None, :] + c.growth_mps * f.tau[:, None]
    cands = np.asarray(cands, float).reshape(-1, 4)
    poses, v = f.braking_poses(np.asarray(pose, float), np.asarray(u_prev, float), cands)
    C, H = len(cands), hp.shape[1]
    dist = rect_point_distance(poses, f.robot.length_m, f.robot.width_m,
                               np.broadcast_to(hp[None, :, :, :2], (C, K1, H, 2)))   # (C,K+1,H)
    clear = dist - radius[None]
    moving = (v > _EPS_V)[:, :, None]
    bad = moving & (clear < 0.0) & (dist < dist[:, :1, :] - _EPS_D)
    nearest = np.where(moving, clear, np.inf).min(axis=(1, 2)) if H else np.full(C, np.inf)
    return bad.any(axis=(1, 2)), nearest, v
