"""LiDAR region of interest: keep points that can belong to people or robots.

A point is kept if it lies inside the hallway's free space (union of
rectangles) at least `margin` away from every wall, at a height in
[z_min, z_max] (removes floor and ceiling returns), within `max_range` of the
sensor.
"""

from __future__ import annotations

import numpy as np


def roi_mask(
    points: np.ndarray, rects: np.ndarray, origin: np.ndarray, *, z_min: float, z_max: float,
    margin: float, max_range: float = np.inf,
) -> np.ndarray:
    """points (N, 3), rects (M, 4) [x0, x1, y0, y1] -> keep mask (N,)."""
    pts = np.asarray(points, dtype=float)
    n = pts.shape[0]
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    # the height band first (most returns are floor and walls), the rest on its survivors;
    # NaN fails every comparison
    z = pts[:, 2]
    idx = np.flatnonzero((z >= z_min) & (z <= z_max))
    x, y = pts[idx, 0], pts[idx, 1]
    inside = np.zeros(idx.size, dtype=bool)
    for x0, x1, y0, y1 in np.asarray(rects, dtype=float).reshape(-1, 4):
        inside |= (x >= x0 + margin) & (x <= x1 - margin) & (y >= y0 + margin) & (y <= y1 - margin)
    # (x, y, z are compared per coordinate: no reduction over the length-3 axis)
    ok = inside & np.isfinite(x) & np.isfinite(y)
    if np.isfinite(max_range):
        zi = z[idx]
        ok &= (x - origin[0]) ** 2 + (y - origin[1]) ** 2 + (zi - origin[2]) ** 2 <= max_range**2
    keep[idx[ok]] = True
    return keep
