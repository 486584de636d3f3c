"""Numpy specification of `edge_node.backproject._backproject_gaussians` (paper eqs. 1-6, see the
`edge_node.backproject` module docstring): `backproject` gives the points and the Jacobian J of
(x, y, z) w.r.t. (u, v, z) for all pixels at once, `backproject_gaussians` the covariance
Sigma = J diag(s_u^2, s_v^2, s_z^2) J^T. Test-only.
"""

from __future__ import annotations

import numpy as np


def backproject(px: np.ndarray, z: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undistorted pixels (..., 2) at heights z (...) -> (points (..., 3), J (..., 3, 3), ok (...)).

    J[..., :, k] is the derivative of (x, y, z) w.r.t. (u, v, z)[k]. ok is False
    where the ray is parallel to the plane or the point lies behind the camera;
    there the outputs are finite fill (0, identity).
    """
    px = np.asarray(px, dtype=float)
    z = np.asarray(z, dtype=float)
    u, v = px[..., 0], px[..., 1]
    h = H
    a11 = h[0, 0] - u * h[2, 0]
    a12 = h[0, 1] - u * h[2, 1]
    a21 = h[1, 0] - v * h[2, 0]
    a22 = h[1, 1] - v * h[2, 1]
    w3 = h[2, 2] * z + h[2, 3]
    b1 = u * w3 - (h[0, 2] * z + h[0, 3])
    b2 = v * w3 - (h[1, 2] * z + h[1, 3])
    det = a11 * a22 - a12 * a21
    good_det = np.abs(det) > 1e-9 * (np.abs(a11 * a22) + np.abs(a12 * a21) + 1e-300)
    inv = 1.0 / np.where(good_det, det, 1.0)
    x = (b1 * a22 - a12 * b2) * inv
    y = (a11 * b2 - a21 * b1) * inv
    w = h[2, 0] * x + h[2, 1] * y + w3
    ok = good_det & (w > 1e-6) & np.isfinite(x) & np.isfinite(y)
    # A^-1 = [[a22, -a12], [-a21, a11]] / det
    gz1 = u * h[2, 2] - h[0, 2]
    gz2 = v * h[2, 2] - h[1, 2]
    J = np.zeros(px.shape[:-1] + (3, 3))
    J[..., 0, 0] = a22 * w * inv
    J[..., 1, 0] = -a21 * w * inv
    J[..., 0, 1] = -a12 * w * inv
    J[..., 1, 1] = a11 * w * inv
    J[..., 0, 2] = (a22 * gz1 - a12 * gz2) * inv
    J[..., 1, 2] = (-a21 * gz1 + a11 * gz2) * inv
    J[..., 2, 2] = 1.0
    pts = np.stack([x, y, np.broadcast_to(z, x.shape)], -1)
    pts = np.where(ok[..., None], pts, 0.0)
    J = np.where(ok[..., None, None], J, np.eye(3))
    return pts, J, ok


def backproject_gaussians(px, z_mean, sigma_px, z_sd, H):
    """(mean (..., 3), cov (..., 3, 3), ok (...)) as `edge_node.backproject.backproject_gaussians`:
    Sigma = J diag(s^2, s^2, s_z^2) J^T where ok, else mean 0, cov I."""
    pts, J, ok = backproject(px, z_mean, H)
    shape = ok.shape
    s2 = np.broadcast_to(np.asarray(sigma_px, float), shape) ** 2
    d = np.stack([s2, s2, np.broadcast_to(np.asarray(z_sd, float), shape) ** 2], -1)
    cov = np.where(ok[..., None, None], J @ (d[..., :, None] * np.swapaxes(J, -1, -2)), np.eye(3))
    return pts, cov, ok
