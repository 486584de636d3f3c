"""Personal-space fields (paper eqs. 12-15) and the symmetric baseline field.

For a human P at ``(x_p, y_p, theta_p)`` and a point Q:
    d = R(theta_p)^T (q - p)                                              (12)
    gamma = 0.5 (tanh(k d_x / 2) + 1)                                     (13)
    Omega = gamma exp(-0.5 d^T Sf^-1 d) + (1 - gamma) exp(-0.5 d^T Sr^-1 d) (14)
    Sf = diag(s_xx^2, s_yy^2), Sr = diag(s_yy^2, s_yy^2), s_xx = 2 s_yy   (15)
(s_xx, s_yy are length scales, see ``PSFieldConfig``.) The symmetric field of the
MPC+PF baseline (Rasekhipour et al. 2016) is Omega = exp(-|d|^2 / (2 sigma^2)).

Both fields evaluate vectorised over horizon steps K, humans H and footprint
points M: points ``(K, M, 2)``, humans ``(K, H, 3)`` -> value ``(K, H, M)``,
gradient w.r.t. the point ``(K, H, M, 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _local(points: np.ndarray, humans: np.ndarray):
    dx = points[:, None, :, 0] - humans[:, :, None, 0]
    dy = points[:, None, :, 1] - humans[:, :, None, 1]
    c = np.cos(humans[:, :, None, 2])
    s = np.sin(humans[:, :, None, 2])
    return c * dx + s * dy, -s * dx + c * dy, c, s


@dataclass(frozen=True)
class PersonalSpaceField:
    """The paper's asymmetric field; twice as long in front (d_x > 0) as behind and to the sides."""

    s_xx: float
    s_yy: float
    k: float

    def value_grad(self, points: np.ndarray, humans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d_x, d_y, c, s = _local(points, humans)
        th = np.tanh(0.5 * self.k * d_x)
        gamma = 0.5 * (th + 1.0)
        ixx, iyy = 1.0 / self.s_xx**2, 1.0 / self.s_yy**2
        e_f = np.exp(-0.5 * (d_x * d_x * ixx + d_y * d_y * iyy))
        e_r = np.exp(-0.5 * (d_x * d_x + d_y * d_y) * iyy)
        omega = gamma * e_f + (1.0 - gamma) * e_r
        # dOmega/dd_x = dgamma (e_f - e_r) - gamma e_f d_x / s_xx^2 - (1 - gamma) e_r d_x / s_yy^2
        dgamma = 0.25 * self.k * (1.0 - th * th)
        g_dx = dgamma * (e_f - e_r) - d_x * (gamma * e_f * ixx + (1.0 - gamma) * e_r * iyy)
        g_dy = -d_y * iyy * omega
        # grad_q = R(theta) [dOmega/dd_x, dOmega/dd_y]
        grad = np.stack([c * g_dx - s * g_dy, s * g_dx + c * g_dy], -1)
        return omega, grad


@dataclass(frozen=True)
class SymmetricField:
    """Isotropic Gaussian potential of the MPC+PF baseline."""

    sigma: float

    def value_grad(self, points: np.ndarray, humans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx = points[:, None, :, 0] - humans[:, :, None, 0]
        dy = points[:, None, :, 1] - humans[:, :, None, 1]
        inv = 1.0 / self.sigma**2
        omega = np.exp(-0.5 * (dx * dx + dy * dy) * inv)
        grad = np.stack([-dx * inv * omega, -dy * inv * omega], -1)
        return omega, grad
