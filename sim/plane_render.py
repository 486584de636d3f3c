"""Render a flat textured plane (a ChArUco board, floor markers) through a calibrated camera.

(R_cp, t_cp) map plane points to the camera (x_c = R_cp X_p + t_cp). For every
output pixel u (distorted) the pinhole ray is r = [x_n, 1] with
x_n = undistort(K^-1 u) (cv2.undistortPoints, the inverse of the camera's
distortion); in the plane's frame

    origin  o = -R_cp^T t_cp,   direction  v = R_cp^T r
    hit on the plane z = 0:  s = -o_z / v_z,  (X, Y) = o_xy + s v_xy
    texture pixel:           (X, Y) / texel_m + origin_px

The texture is sampled with cv2.remap (bilinear); pixels whose ray misses the
plane or the texture get `background`. Output (H, W) uint8.
"""

from __future__ import annotations

import cv2
import numpy as np


def pixel_rays(K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Camera-frame rays [x_n, y_n, 1] (H * W, 3) of every pixel, row-major (reusable across views)."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    px = np.stack([u.ravel(), v.ravel()], -1).reshape(-1, 1, 2)
    xn = cv2.undistortPoints(px, K, dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10))
    return np.concatenate([xn.reshape(-1, 2), np.ones((xn.shape[0], 1))], axis=1)


def render_plane(texture: np.ndarray, texel_m: float, K: np.ndarray, dist: np.ndarray, R_cp: np.ndarray,
                 t_cp: np.ndarray, size: tuple[int, int], origin_px: tuple[float, float] = (0.0, 0.0),
                 background: int = 128, rays: np.ndarray | None = None) -> np.ndarray:
    """texture (h, w) uint8 lying on the plane z = 0 with texel (i, j) at
    ((j - origin_x) * texel_m, (i - origin_y) * texel_m); size = (W, H) of the image;
    rays: `pixel_rays(K, dist, size)` if already computed."""
    w, h = size
    if rays is None:
        rays = pixel_rays(K, dist, size)
    o = -R_cp.T @ t_cp
    vv = rays @ R_cp  # (R_cp^T r)^T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -o[2] / vv[:, 2]
    hit = s > 0
    X = o[0] + s * vv[:, 0]
    Y = o[1] + s * vv[:, 1]
    map_x = np.where(hit, X / texel_m + origin_px[0], -10).astype(np.float32).reshape(h, w)
    map_y = np.where(hit, Y / texel_m + origin_px[1], -10).astype(np.float32).reshape(h, w)
    return cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=background)
