"""Hierarchical clustering of LiDAR points that respects the scan pattern.

People are vertical columns of points; neighbouring returns on one body are
close horizontally, while the spacing between returns grows with range
(range x angular step). Single-linkage clustering (scipy) on the normalised
horizontal distance

    D_ij = |p_i - p_j|_xy / max(base, factor * step * (r_i + r_j) / 2)

cut at 1 merges points closer than the local point spacing allows, so far
people do not fall apart and near people stay separate.

A single-linkage tree cut at distance 1 groups exactly the points joined by a
chain of pairs with D_ij <= 1 (the cophenetic distance is the minimax edge of
the best chain), so the clusters are computed as the connected components of
that pair graph, in one compiled pass: candidate pairs from a grid of cell size
s_max = max(base, factor * step * max r) (neighbouring cells only), D_ij <= 1
per pair, union-find (a KD-tree pair list plus scipy.sparse.csgraph spent ~0.5
ms on ~10^4 pairs); O(N log N + E) instead of the O(N^2) distance matrix. The scipy linkage
form is its specification (tests/reference/cluster_spec.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class Clusters:
    """labels (N,) in 0..K-1 or -1 (noise); centroid (K, 3); extent (K,) horizontal size (m); count (K,)."""

    labels: np.ndarray
    centroid: np.ndarray
    extent: np.ndarray
    count: np.ndarray

    @property
    def k(self) -> int:
        return int(self.count.shape[0])


def cluster_points(
    points: np.ndarray, origin: np.ndarray, angular_step_rad: float, *, base_m: float, spacing_factor: float,
    min_points: int,
) -> Clusters:
    """Cluster points (N, 3) seen from origin (3,) (see module docstring)."""
    pts = np.asarray(points, dtype=float)
    n = pts.shape[0]
    if n == 0:
        return Clusters(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64))
    if n == 1:
        raw = np.zeros(1, np.int64)
    else:
        raw = _components(pts[:, :2], origin, angular_step_rad, base_m, spacing_factor)
    counts = np.bincount(raw)
    good = np.flatnonzero(counts >= min_points)
    remap = np.full(counts.shape[0], -1)
    remap[good] = np.arange(good.size)
    labels = remap[raw]
    k = good.size
    sel = labels >= 0
    lab = labels[sel]
    q = pts[sel]
    cnt = np.bincount(lab, minlength=k)
    cen = np.stack([np.bincount(lab, weights=q[:, c], minlength=k) for c in range(3)], -1) / np.maximum(cnt, 1)[:, None]
    order = np.argsort(lab, kind="stable")
    starts = np.searchsorted(lab[order], np.arange(k))
    if k:
        qs = q[order, :2]
        ext = np.max(np.maximum.reduceat(qs, starts, axis=0) - np.minimum.reduceat(qs, starts, axis=0), axis=1)
    else:
        ext = np.zeros(0)
    return Clusters(labels, cen, ext, cnt.astype(np.int64))


def _components(xy: np.ndarray, origin: np.ndarray, angular_step_rad: float, base_m: float,
                spacing_factor: float) -> np.ndarray:
    """Labels (N,) of the connected components of the pairs with D_ij <= 1 (module docstring):
    |p_i - p_j| <= s_ij = max(base, factor * step * (r_i + r_j) / 2) <= s_max. xy (N, 2)."""
    r = np.hypot(xy[:, 0] - origin[0], xy[:, 1] - origin[1])
    s_max = max(base_m, spacing_factor * angular_step_rad * float(r.max()))
    return _grid_components(np.ascontiguousarray(xy, dtype=float), r, float(s_max), float(base_m),
                            float(spacing_factor * angular_step_rad))


@njit("int64[::1](float64[:, ::1], float64[::1], float64, float64, float64)", cache=True)
def _grid_components(xy, r, s_max, base, k_range):  # pragma: no cover - compiled
    """Union-find over the pairs |p_i - p_j| <= max(base, k_range (r_i + r_j) / 2): candidate
    pairs from a square grid of cell size s_max (a pair within s_max lies in neighbouring
    cells), points sorted by cell key, each cell's run found by binary search. Labels (N,)
    numbered in order of each component's first point; union by smaller root, path halving."""
    n = xy.shape[0]
    x0, y0 = xy[:, 0].min(), xy[:, 1].min()
    cx = np.floor((xy[:, 0] - x0) / s_max).astype(np.int64)
    cy = np.floor((xy[:, 1] - y0) / s_max).astype(np.int64)
    ny = cy.max() + 3
    key = (cx + 1) * ny + (cy + 1)  # neighbours' keys stay >= 0
    order = np.argsort(key)
    skey = key[order]
    parent = np.arange(n)
    s2 = s_max * s_max
    # each unordered pair once: the rest of the own cell's run, then the half-neighbourhood
    # (0, +1), (+1, -1), (+1, 0), (+1, +1)
    for ii in range(n):
        i = order[ii]
        for nb in range(5):
            if nb == 0:
                kk, lo = key[i], ii + 1
            else:
                kk = key[i] + (0 if nb == 1 else 1) * ny + (1 if nb == 1 else nb - 3)
                lo = np.searchsorted(skey, kk)
            while lo < n and skey[lo] == kk:
                j = order[lo]
                lo += 1
                ex, ey = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
                d2 = ex * ex + ey * ey
                if d2 > s2:
                    continue
                lim = max(base, k_range * 0.5 * (r[i] + r[j]))
                if d2 > lim * lim:
                    continue
                a, b = i, j
                while parent[a] != a:
                    parent[a] = parent[parent[a]]
                    a = parent[a]
                while parent[b] != b:
                    parent[b] = parent[parent[b]]
                    b = parent[b]
                if a < b:
                    parent[b] = a
                elif b < a:
                    parent[a] = b
    labels = np.empty(n, np.int64)
    nxt = 0
    for i in range(n):
        q = i
        while parent[q] != q:
            q = parent[q]
        if q == i:
            labels[i] = nxt
            nxt += 1
        else:
            labels[i] = labels[q]  # the root is the component's lowest point: labelled already
    return labels
