"""Numpy specification of `central_layer.planning.safety_kernel.first_safe` (the braking-safe
filter's check, `central_layer.planning.safety` module docstring): every candidate against every
person at once, where the kernel goes candidate by candidate and stops at the first safe one.
Test-only.
"""

from __future__ import annotations

import numpy as np

from central_layer.planning.prediction import predict_cvtr
from central_layer.planning.safety import _EPS_D, _EPS_V, BrakingSafetyFilter
from schemas import kinematics as kin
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
    poses, v = braking_poses(f, np.asarray(pose, float), np.asarray(u_prev, float), cands)
    C, H = len(cands), hp.shape[1]
    dist = rect_point_distance(poses, f.robot.length_m, f.robot.width_m,
                               np.broadcast_to(hp[None, :, :, :2], (C, K1, H, 2)))   # (C,K+1,H)
    clear = dist - radius[None]
    moving = (v > _EPS_V)[:, :, None]
    bad = moving & (clear < 0.0) & (dist < dist[:, :1, :] - _EPS_D)
    nearest = np.where(moving, clear, np.inf).min(axis=(1, 2)) if H else np.full(C, np.inf)
    return bad.any(axis=(1, 2)), nearest, v


def braking_poses(f: BrakingSafetyFilter, pose: np.ndarray, u_prev: np.ndarray, cands: np.ndarray):
    """Poses ``(C, K+1, 3)`` and speeds ``(C, K+1)`` of filter f's braking manoeuvres of ``cands (C, 4)``
    (the safety module docstring's closed form, which the kernel integrates on the grid)."""
    pose = np.asarray(pose, float)
    cands = np.asarray(cands, float).reshape(-1, 4)
    v0 = float(np.max(np.abs(u_prev[:2])))
    vc = np.max(np.abs(cands[:, :2]), axis=1)                            # (C,)
    unit = cands.copy()
    prev_dir = np.asarray(u_prev[:2], float) / max(v0, 1e-12)
    small = vc < 1e-9
    unit[:, :2] = np.where(small[:, None], prev_dir[None, :], cands[:, :2] / np.maximum(vc, 1e-12)[:, None])
    d = kin.derivatives(np.zeros((len(cands), 3)), unit, f.robot.l_f, f.robot.l_r)   # (C,3) at psi=0
    speed = np.hypot(d[:, 0], d[:, 1])
    course = np.arctan2(d[:, 1], d[:, 0])
    w = d[:, 2]
    v = f.speed_profiles(v0, vc)                                       # (C,K+1)
    sig = _sigma(f, v)
    # X = X0 + |v^| sigma cos(theta0 + w^ sigma / 2) sinc(w^ sigma / 2) (the arc's chord; = the module
    # docstring's formula, finite at w^ = 0), Y likewise with sin
    half = 0.5 * w[:, None] * sig
    chord = speed[:, None] * sig * np.sinc(half / np.pi)
    th = pose[2] + course[:, None] + half
    out = np.empty(sig.shape + (3,))
    out[..., 0] = pose[0] + chord * np.cos(th)
    out[..., 1] = pose[1] + chord * np.sin(th)
    out[..., 2] = pose[2] + 2.0 * half
    return out, v

def _sigma(f: BrakingSafetyFilter, v: np.ndarray) -> np.ndarray:
    """sigma(tau) = int_0^tau v (trapezoid on the grid) ``(C, K+1)``."""
    sig = np.zeros_like(v)
    np.cumsum(0.5 * f.cfg.check_dt_s * (v[:, 1:] + v[:, :-1]), axis=1, out=sig[:, 1:])
    return sig
