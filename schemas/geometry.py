"""Planar geometry shared by the planner, the metrics and the simulated world.

Robot footprint: a rectangle of ``length x width`` centred on the CG, long axis
along the body x axis. Hallway: free space = union of axis-aligned rectangles
(``HallwayConfig.segments``); walls are the parts of the rectangles' edges that
do not lie inside another rectangle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.config.world import HallwayConfig

_TWO_PI = 2.0 * math.pi  # one turn [rad]


def rotation(psi: np.ndarray | float) -> np.ndarray:
    """R(psi) = [[cos, -sin], [sin, cos]], shape ``(..., 2, 2)``."""
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def footprint_corners_body(length: float, width: float) -> np.ndarray:
    """Corners in the body frame, counter-clockwise from front-left: ``(4, 2)``."""
    a, b = 0.5 * length, 0.5 * width
    return np.array([[a, b], [-a, b], [-a, -b], [a, -b]], dtype=float)


def footprint_border_points(length: float, width: float, spacing: float) -> np.ndarray:
    """Points on the footprint border (corners included), spacing <= ``spacing``: ``(M, 2)``."""
    a, b = 0.5 * length, 0.5 * width
    n_long = max(int(np.ceil(length / spacing)), 1)
    n_short = max(int(np.ceil(width / spacing)), 1)
    xs = np.linspace(-a, a, n_long + 1)
    ys = np.linspace(-b, b, n_short + 1)
    pts = [np.stack([xs, np.full_like(xs, b)], 1), np.stack([xs, np.full_like(xs, -b)], 1)]
    if n_short > 1:
        pts += [np.stack([np.full(n_short - 1, a), ys[1:-1]], 1), np.stack([np.full(n_short - 1, -a), ys[1:-1]], 1)]
    return np.concatenate(pts, 0)


def to_world(pose: np.ndarray, body_points: np.ndarray) -> np.ndarray:
    """q = p + R(psi) b for poses ``(..., 3)`` and body points ``(M, 2)`` -> ``(..., M, 2)``."""
    pose = np.asarray(pose, dtype=float)
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    bx, by = body_points[:, 0], body_points[:, 1]
    x = pose[..., 0:1] + c * bx - s * by
    y = pose[..., 1:2] + s * bx + c * by
    return np.stack([x, y], -1)


def rect_point_distance(pose: np.ndarray, length: float, width: float, points: np.ndarray) -> np.ndarray:
    """Signed distance from the robot rectangle border to points (negative inside).

    pose ``(..., 3)``, points ``(..., N, 2)`` (broadcast over leading dims) -> ``(..., N)``.
    In the body frame b = R^T (q - p): outside distance = |max(|b| - half, 0)|,
    inside distance = max(|b_x| - a, |b_y| - h) (<= 0).
    """
    pose = np.asarray(pose, dtype=float)
    d = np.asarray(points, dtype=float) - pose[..., None, 0:2]
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    bx = np.abs(c * d[..., 0] + s * d[..., 1]) - 0.5 * length
    by = np.abs(-s * d[..., 0] + c * d[..., 1]) - 0.5 * width
    outside = np.hypot(np.maximum(bx, 0.0), np.maximum(by, 0.0))
    inside = np.minimum(np.maximum(bx, by), 0.0)
    return outside + inside


def rect_point_closest(pose: np.ndarray, length: float, width: float, points: np.ndarray):
    """Closest border point of the rectangle to each point and the signed distance.

    pose ``(3,)``, points ``(N, 2)`` -> (closest ``(N, 2)`` world, signed distance ``(N,)``).
    """
    pose = np.asarray(pose, dtype=float)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = np.asarray(points, dtype=float) - pose[:2]
    bx = c * d[:, 0] + s * d[:, 1]
    by = -s * d[:, 0] + c * d[:, 1]
    a, h = 0.5 * length, 0.5 * width
    cx, cy = np.clip(bx, -a, a), np.clip(by, -h, h)
    inside = (np.abs(bx) <= a) & (np.abs(by) <= h)
    # For inside points push to the nearest face.
    to_x = (a - np.abs(bx)) < (h - np.abs(by))
    cx = np.where(inside & to_x, np.sign(bx + 1e-300) * a, cx)
    cy = np.where(inside & ~to_x, np.sign(by + 1e-300) * h, cy)
    closest = np.stack([pose[0] + c * cx - s * cy, pose[1] + s * cx + c * cy], 1)
    return closest, rect_point_distance(pose, length, width, points)


def hallway_rects(hallway: HallwayConfig) -> np.ndarray:
    """The free space's rectangles ``(M, 4)`` [x_min, x_max, y_min, y_max] of a HallwayConfig."""
    return np.array([[s.x_min, s.x_max, s.y_min, s.y_max] for s in hallway.segments], dtype=float)


@dataclass(frozen=True)
class HallwayGeometry:
    """Free space as rectangles ``rects (S, 4)`` [x_min, x_max, y_min, y_max], wall
    segments ``walls (W, 2, 2)`` with unit normals pointing into free space
    ``normals (W, 2)``, and the reflex (inner) corners of the free space ``inner_corners (V, 2)``.
    """

    rects: np.ndarray
    walls: np.ndarray
    normals: np.ndarray
    inner_corners: np.ndarray

    @staticmethod
    def from_config(cfg: HallwayConfig) -> "HallwayGeometry":
        rects = hallway_rects(cfg)
        walls, normals = _walls(rects)
        return HallwayGeometry(rects, walls, normals, _inner_corners(rects))

    def inside(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True where a point ``(..., 2)`` lies in some rectangle shrunk by ``margin``."""
        p = np.asarray(points, dtype=float)[..., None, :]
        r = self.rects
        ok = (
            (p[..., 0] >= r[:, 0] + margin)
            & (p[..., 0] <= r[:, 1] - margin)
            & (p[..., 1] >= r[:, 2] + margin)
            & (p[..., 1] <= r[:, 3] - margin)
        )
        return ok.any(-1)

    def best_rect(self, points: np.ndarray) -> np.ndarray:
        """Index of the rectangle in which each point ``(..., 2)`` has the largest margin
        (signed distance to the rectangle's nearest edge; also defined outside)."""
        p = np.asarray(points, dtype=float)[..., None, :]
        r = self.rects
        margin = np.minimum.reduce(
            [p[..., 0] - r[:, 0], r[:, 1] - p[..., 0], p[..., 1] - r[:, 2], r[:, 3] - p[..., 1]]
        )
        return np.argmax(margin, -1)

    def wall_distance(self, points: np.ndarray):
        """Distance from points ``(N, 2)`` to every wall: (dist ``(N, W)``, closest ``(N, W, 2)``)."""
        p = np.asarray(points, dtype=float)[:, None, :]
        a, b = self.walls[None, :, 0], self.walls[None, :, 1]
        ab = b - a
        t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
        closest = a + t[..., None] * ab
        return np.linalg.norm(p - closest, axis=-1), closest

    def footprint_inside(self, pose: np.ndarray, length: float, width: float) -> bool:
        """Whether the rectangle lies in free space: corners inside and no inner corner inside it."""
        corners = to_world(np.asarray(pose, float), footprint_corners_body(length, width))
        if not bool(self.inside(corners).all()):
            return False
        if len(self.inner_corners) == 0:
            return True
        return bool((rect_point_distance(pose, length, width, self.inner_corners) >= 0).all())


def _subtract(lo: float, hi: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    pieces = [(lo, hi)]
    for c0, c1 in cuts:
        nxt = []
        for p0, p1 in pieces:
            if c1 <= p0 or c0 >= p1:
                nxt.append((p0, p1))
                continue
            if c0 > p0:
                nxt.append((p0, c0))
            if c1 < p1:
                nxt.append((c1, p1))
        pieces = nxt
    return [(a, b) for a, b in pieces if b - a > 1e-9]


def _walls(rects: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    walls, normals = [], []
    for i, (x0, x1, y0, y1) in enumerate(rects):
        # (fixed coordinate, axis of the fixed coordinate, span lo, span hi, inward normal)
        edges = [
            (y0, 1, x0, x1, (0.0, 1.0)),
            (y1, 1, x0, x1, (0.0, -1.0)),
            (x0, 0, y0, y1, (1.0, 0.0)),
            (x1, 0, y0, y1, (-1.0, 0.0)),
        ]
        for fixed, axis, lo, hi, n in edges:
            cuts = []
            for j, (u0, u1, v0, v1) in enumerate(rects):
                if j == i:
                    continue
                f_lo, f_hi = (v0, v1) if axis == 1 else (u0, u1)
                s_lo, s_hi = (u0, u1) if axis == 1 else (v0, v1)
                strictly_inside = f_lo < fixed < f_hi
                # A collinear edge of an earlier rectangle with the same normal is the same wall.
                same_edge = j < i and (
                    (fixed == f_lo and n[axis] > 0) or (fixed == f_hi and n[axis] < 0)
                )
                # The edge borders another rectangle on its other side: not a wall.
                across = (fixed == f_hi and n[axis] > 0) or (fixed == f_lo and n[axis] < 0)
                if strictly_inside or same_edge or across:
                    cuts.append((s_lo, s_hi))
            for a, b in _subtract(lo, hi, cuts):
                if axis == 1:
                    walls.append([[a, fixed], [b, fixed]])
                else:
                    walls.append([[fixed, a], [fixed, b]])
                normals.append(n)
    return np.array(walls, dtype=float).reshape(-1, 2, 2), np.array(normals, dtype=float).reshape(-1, 2)


def _inner_corners(rects: np.ndarray) -> np.ndarray:
    xs = np.unique(np.concatenate([rects[:, 0], rects[:, 1]]))
    ys = np.unique(np.concatenate([rects[:, 2], rects[:, 3]]))
    eps = 1e-6
    out = []
    for x in xs:
        for y in ys:
            probes = np.array([[x + eps, y + eps], [x - eps, y + eps], [x - eps, y - eps], [x + eps, y - eps]])
            p = probes[:, None, :]
            free = (
                (p[..., 0] >= rects[:, 0]) & (p[..., 0] <= rects[:, 1]) & (p[..., 1] >= rects[:, 2]) & (p[..., 1] <= rects[:, 3])
            ).any(-1)
            if free.sum() == 3:
                out.append([x, y])
    return np.array(out, dtype=float).reshape(-1, 2)


def wrap_angle(a):
    """Wrap angles to (-pi, pi]: a float -> a float, an array ``(...)`` -> an array ``(...)``.

    The one wrap of the house:
        w = pi - ((pi - a) mod 2 pi)      (mod with the sign of the divisor: np.mod, Python's %)
    and the one rounding case that lands on -pi (a a few ulps beyond +-pi) moved to pi.

    Written so numba compiles it for float64: the tracking and fusion kernels compile this very
    function (`central_layer.tracking_kernel.wrap_angle`); numba resolves the `isinstance` at
    compile time. (An angle in range comes back only up to the rounding of pi - a, ~4e-16 rad.)
    Numba's on-disk cache of a kernel does not watch the files of the functions it compiles in:
    after editing this one, delete `central_layer/__pycache__/*_kernel.*.nb[ic]` (and the deployed
    `NUMBA_CACHE_DIR`, deploy/README.md) (the kernels'
    equivalence tests fail on a stale cache).
    """
    if not isinstance(a, float):
        a = np.asarray(a, dtype=float)
    w = math.pi - (math.pi - a) % _TWO_PI
    return w + _TWO_PI * (w <= -math.pi)
