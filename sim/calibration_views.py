"""Synthetic calibration images of a known camera: ChArUco board views and a floor with ArUco markers.

Both are rendered with `sim.plane_render` through the camera's true K,
distortion and pose, then blurred slightly and given Gaussian grey-level
noise, so `edge_node.calibration` can be checked against the truth.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from edge_node.calibration.extrinsics import FloorMarker
from edge_node.calibration.intrinsics import BoardSpec
from schemas.config.sensors import CameraConfig
from sim.plane_render import pixel_rays, render_plane


def _noisy(img: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    return np.clip(img + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)


def board_views(cam: CameraConfig, spec: BoardSpec, n: int, rng: np.random.Generator,
                noise: float = 2.0, px_per_square: int = 80) -> list[np.ndarray]:
    """n views (H, W) uint8 of the board at 0.5-1.1 m, tilted up to ~40 deg, spread over the whole image
    (views may run over the border: ChArUco corners are identified one by one, and the image corners,
    where distortion is strongest, must be covered)."""
    K, dist = cam.K(), cam.dist()
    w, h = cam.resolution
    tex = spec.image(px_per_square)
    texel = spec.square_m / px_per_square
    bw, bh = spec.squares[0] * spec.square_m, spec.squares[1] * spec.square_m
    rays = pixel_rays(K, dist, (w, h))
    views = []
    while len(views) < n:
        z = rng.uniform(0.5, 1.1)
        u, v = rng.uniform(0.08 * w, 0.92 * w), rng.uniform(0.08 * h, 0.92 * h)
        centre = z * np.linalg.solve(K, [u, v, 1.0])
        rvec = np.array([rng.uniform(-0.7, 0.7), rng.uniform(-0.7, 0.7), rng.uniform(-0.4, 0.4)])
        R, _ = cv2.Rodrigues(rvec)
        t = centre - R @ np.array([bw / 2, bh / 2, 0.0])
        corners = np.array([[0, 0, 0], [bw, 0, 0], [bw, bh, 0], [0, bh, 0]], float)
        px, _ = cv2.projectPoints(corners, rvec, t, K, dist)
        px = px.reshape(-1, 2)
        inside = (px[:, 0] > 0) & (px[:, 0] < w) & (px[:, 1] > 0) & (px[:, 1] < h)
        if np.any((R @ corners.T).T[:, 2] + t[2] < 0.2) or inside.sum() < 2:
            continue
        img = render_plane(tex, texel, K, dist, R, t, (w, h), origin_px=(-0.5, -0.5), rays=rays)
        views.append(_noisy(img, rng, noise))
    return views


def floor_markers_image(cam: CameraConfig, markers: list[FloorMarker], dictionary: str, rng: np.random.Generator,
                        noise: float = 2.0, texel_m: float = 0.005, extent: tuple[float, float, float, float] | None = None
                        ) -> np.ndarray:
    """The camera's image (H, W) uint8 of a grey floor (z = 0) with upright (yaw 0) markers drawn on it."""
    if any(m.yaw_deg != 0.0 or m.z != 0.0 for m in markers):
        raise ValueError("the synthetic floor draws markers with yaw_deg = 0 on z = 0 only")
    x0, x1, y0, y1 = extent or (min(m.x for m in markers) - 2, max(m.x for m in markers) + 2,
                                min(m.y for m in markers) - 2, max(m.y for m in markers) + 2)
    # plane frame P: x_p = X - x0, y_p = y1 - Y, z_p = -Z (texture rows grow with -Y: markers upright)
    W, H = int(math.ceil((x1 - x0) / texel_m)), int(math.ceil((y1 - y0) / texel_m))
    tex = np.full((H, W), 150, np.uint8)
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    for m in markers:
        side = int(round(m.size_m / texel_m))
        img = cv2.aruco.generateImageMarker(d, m.id, side)
        j0 = int(round((m.x - x0) / texel_m - side / 2))
        i0 = int(round((y1 - m.y) / texel_m - side / 2))
        pad = max(2, side // 6)
        tex[i0 - pad:i0 + side + pad, j0 - pad:j0 + side + pad] = 255
        tex[i0:i0 + side, j0:j0 + side] = img
    M = np.diag([1.0, -1.0, -1.0])
    c0 = np.array([x0, y1, 0.0])
    R, t = cam.R(), cam.t()
    img = render_plane(tex, texel_m, cam.K(), cam.dist(), R @ M, R @ c0 + t, tuple(cam.resolution),
                       origin_px=(-0.5, -0.5))
    return _noisy(img, rng, noise)
