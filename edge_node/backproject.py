"""Back-projection of pixels to world points at a prior height (paper eqs. 1-6).

With H = K [R | t] (3, 4) and an undistorted pixel (u, v) of a world point
(x, y, z) at known height z:

    s [u, v, 1]^T = H [x, y, z, 1]^T                                   (1)

eliminating s gives the 2x2 linear system A [x, y]^T = b:            (2)-(3)

    a11 = h11 - u h31   a12 = h12 - u h32   b1 = u (h33 z + h34) - (h13 z + h14)
    a21 = h21 - v h31   a22 = h22 - v h32   b2 = v (h33 z + h34) - (h23 z + h24)

    x = (b1 a22 - a12 b2) / det,  y = (a11 b2 - a21 b1) / det,  det = a11 a22 - a12 a21   (4)

Its Jacobian w.r.t. (u, v, z), with w = h31 x + h32 y + h33 z + h34 (the
projective depth, > 0 in front of the camera):

    d[x, y]/du = A^-1 [w, 0]^T,  d[x, y]/dv = A^-1 [0, w]^T,
    d[x, y]/dz = A^-1 [u h33 - h13, v h33 - h23]^T,   dz/dz = 1           (5)

and the covariance of the back-projected point

    Sigma = J diag(s_u^2, s_v^2, s_z^2) J^T                               (6)
"""

from __future__ import annotations

import numpy as np
from numba import njit


def backproject_gaussians(
    px: np.ndarray, z_mean: np.ndarray, sigma_px: np.ndarray, z_sd: np.ndarray, H: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-joint Gaussians (mean (..., 3), cov (..., 3, 3), ok (...)) from pixels (..., 2),
    height priors z_mean / z_sd (...) and pixel sigmas (...) (eqs. 1-6, point by point in compiled
    code: the numpy form, tests/reference/backproject_spec.py, spent ~60 array calls on ~170 points);
    where not ok (the ray parallel to the plane or the point behind the camera): mean 0, cov I."""
    px = np.asarray(px, dtype=float)
    shape = px.shape[:-1]
    b = lambda a: np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=float), shape)).reshape(-1)  # noqa: E731
    pts, cov, ok = _backproject_gaussians(np.ascontiguousarray(px).reshape(-1, 2), b(z_mean), b(sigma_px), b(z_sd),
                                          np.ascontiguousarray(H, dtype=float))
    return pts.reshape(shape + (3,)), cov.reshape(shape + (3, 3)), ok.reshape(shape)


@njit(cache=True, error_model="numpy")
def _backproject_gaussians(px, z, s, zs, H):  # pragma: no cover - compiled
    """Eqs. (2)-(6) for N points: px (N, 2), z, s, zs (N,), H (3, 4) -> (pts (N, 3), cov (N, 3, 3),
    ok (N,)); where not ok: pts 0, cov I."""
    n = px.shape[0]
    pts = np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    ok = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        u, v, zi = px[i, 0], px[i, 1], z[i]
        # (2)-(3): A [x, y]^T = b
        a11 = H[0, 0] - u * H[2, 0]
        a12 = H[0, 1] - u * H[2, 1]
        a21 = H[1, 0] - v * H[2, 0]
        a22 = H[1, 1] - v * H[2, 1]
        w3 = H[2, 2] * zi + H[2, 3]
        b1 = u * w3 - (H[0, 2] * zi + H[0, 3])
        b2 = v * w3 - (H[1, 2] * zi + H[1, 3])
        det = a11 * a22 - a12 * a21
        good = abs(det) > 1e-9 * (abs(a11 * a22) + abs(a12 * a21) + 1e-300)
        inv = 1.0 / det if good else 1.0
        # (4)
        x = (b1 * a22 - a12 * b2) * inv
        y = (a11 * b2 - a21 * b1) * inv
        w = H[2, 0] * x + H[2, 1] * y + w3
        if not (good and w > 1e-6 and np.isfinite(x) and np.isfinite(y)):
            cov[i, 0, 0] = cov[i, 1, 1] = cov[i, 2, 2] = 1.0
            continue
        ok[i] = True
        pts[i, 0], pts[i, 1], pts[i, 2] = x, y, zi
        # (5): J = [[j00, j01, j02], [j10, j11, j12], [0, 0, 1]]
        gz1 = u * H[2, 2] - H[0, 2]
        gz2 = v * H[2, 2] - H[1, 2]
        j00, j01 = a22 * w * inv, -a12 * w * inv
        j10, j11 = -a21 * w * inv, a11 * w * inv
        j02 = (a22 * gz1 - a12 * gz2) * inv
        j12 = (-a21 * gz1 + a11 * gz2) * inv
        # (6): Sigma = J diag(s^2, s^2, s_z^2) J^T
        s2, z2 = s[i] * s[i], zs[i] * zs[i]
        cov[i, 0, 0] = s2 * (j00 * j00 + j01 * j01) + z2 * j02 * j02
        cov[i, 1, 1] = s2 * (j10 * j10 + j11 * j11) + z2 * j12 * j12
        c01 = s2 * (j00 * j10 + j01 * j11) + z2 * j02 * j12
        cov[i, 0, 1], cov[i, 1, 0] = c01, c01
        cov[i, 0, 2], cov[i, 2, 0] = z2 * j02, z2 * j02
        cov[i, 1, 2], cov[i, 2, 1] = z2 * j12, z2 * j12
        cov[i, 2, 2] = z2
    return pts, cov, ok


def project(points: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (..., 3) -> undistorted pixels (..., 2) with H (eq. 1); depth w (...)."""
    hom = points @ H[:, :3].T + H[:, 3]
    w = hom[..., 2]
    ws = np.where(np.abs(w) > 1e-12, w, 1e-12)
    return hom[..., :2] / ws[..., None], w

