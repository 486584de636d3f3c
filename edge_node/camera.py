"""Calibrated camera geometry used by the edge pipeline (and the virtual camera).

Numbers are computed once from a `CameraConfig`: K, distortion, R, t
(world -> camera), H = K [R | t] (paper eq. 1), centre C and R_wc.
`project` maps world points to *distorted* pixels with cv2.projectPoints;
`undistort` maps distorted pixels to the pinhole pixels H describes.
"""

from __future__ import annotations

import cv2
import numpy as np

from edge_node.undistort import undistort_points
from schemas.config.sensors import CameraConfig


class CameraGeometry:
    """Projection and undistortion for one configured camera."""

    def __init__(self, cfg: CameraConfig) -> None:
        self.cfg = cfg
        self.id = cfg.id
        self.K = cfg.K()
        self.dist = cfg.dist()
        self.R = cfg.R()
        self.R_wc = cfg.R_wc()
        self.t = cfg.t()
        self.H = cfg.H()
        self.center = cfg.center()
        self.rvec, _ = cv2.Rodrigues(self.R)
        self.width, self.height = cfg.resolution
        half_w = max(cfg.cx, self.width - cfg.cx) / cfg.fx
        half_h = max(cfg.cy, self.height - cfg.cy) / cfg.fy
        self._bound = 1.3 * np.array([half_w, half_h])

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> camera-frame points (..., 3)."""
        return points @ self.R.T + self.t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) -> (distorted pixels (..., 2), valid (...,)).

        x_c = R X + t; pixel = K distort(x_c[:2] / x_c[2]) (cv2.projectPoints). valid is
        False behind the camera (depth < 0.05 m) or beyond 1.3x the field of view (where
        the distortion polynomial folds); such pixels are 0.
        """
        pts = np.asarray(points, dtype=float)
        shape = pts.shape[:-1]
        flat = pts.reshape(-1, 3)
        cam = self.to_camera(flat)
        z = cam[:, 2]
        zs = np.where(z > 0.05, z, 1.0)
        norm = cam[:, :2] / zs[:, None]
        # per coordinate (no reductions over the length-2 / length-3 axes)
        valid = ((z > 0.05) & (np.abs(norm[:, 0]) < self._bound[0]) & (np.abs(norm[:, 1]) < self._bound[1])
                 & np.isfinite(flat[:, 0]) & np.isfinite(flat[:, 1]) & np.isfinite(flat[:, 2]))
        px = np.zeros((flat.shape[0], 2))
        if np.any(valid):
            out, _ = cv2.projectPoints(flat[valid].reshape(-1, 1, 3), self.rvec, self.t, self.K, self.dist)
            px[valid] = out.reshape(-1, 2)
        return px.reshape(shape + (2,)), valid.reshape(shape)

    def undistort(self, px: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., 2) -> undistorted pixels (..., 2)."""
        return undistort_points(px, self.K, self.dist)

    def in_image(self, px: np.ndarray, valid: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """valid & inside [margin, size - 1 - margin] (same leading shape)."""
        return (
            valid
            & (px[..., 0] >= margin)
            & (px[..., 0] <= self.width - 1 - margin)
            & (px[..., 1] >= margin)
            & (px[..., 1] <= self.height - 1 - margin)
        )
