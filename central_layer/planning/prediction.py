"""Constant velocity and turn rate (CVTR) prediction of humans over the horizon.

Human state ``[x, y, yaw, v, omega]``; for t = k T_s:
    yaw(t) = yaw + omega t
    x(t) = x + v/omega (sin(yaw + omega t) - sin yaw),  y(t) = y - v/omega (cos(yaw + omega t) - cos yaw)
    (straight line x + v t cos yaw, y + v t sin yaw when |omega| ~ 0).
"""

from __future__ import annotations

import numpy as np


# Below this turn rate [rad/s] a person walks straight (the arc formula divides by omega).
_STRAIGHT_OMEGA = 1e-6


def predict_cvtr(humans: np.ndarray, n_steps: int, t_s: float, max_omega: float = 1.0) -> np.ndarray:
    """Predicted ``[x, y, yaw]`` at steps 1..n_steps: ``(n_steps, H, 3)`` from ``humans (H, 5)``.

    omega is clipped to ``|omega| <= max_omega`` (a tracker's turn rate is noisy; people do not spin).
    """
    h = np.asarray(humans, dtype=float).reshape(-1, 5)
    t = t_s * np.arange(1, n_steps + 1)[:, None]
    x, y, yaw, v = h[:, 0], h[:, 1], h[:, 2], h[:, 3]
    om = np.clip(h[:, 4], -max_omega, max_omega)
    yaw_t = yaw + om * t
    small = np.abs(om) < _STRAIGHT_OMEGA
    om_safe = np.where(small, 1.0, om)
    px = np.where(small, x + v * t * np.cos(yaw), x + v / om_safe * (np.sin(yaw_t) - np.sin(yaw)))
    py = np.where(small, y + v * t * np.sin(yaw), y - v / om_safe * (np.cos(yaw_t) - np.cos(yaw)))
    return np.stack([px, py, yaw_t], -1)
