"""Numpy (scipy) specification of `edge_node.lidar.cluster._grid_components`: single linkage on

    D_ij = |p_i - p_j|_xy / max(base, factor * step * (r_i + r_j) / 2)

cut at 1 (the `edge_node.lidar.cluster` module docstring), labels renumbered in order of each
cluster's first point as the kernel numbers its components. Test-only.
"""

from __future__ import annotations

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import pdist


def single_linkage_labels(xy: np.ndarray, origin: np.ndarray, angular_step_rad: float, base_m: float,
                          spacing_factor: float) -> np.ndarray:
    """Cluster labels (N,) of xy (N, 2) seen from origin: scipy single linkage on D_ij cut at 1,
    numbered in order of each cluster's first point."""
    n = xy.shape[0]
    r = np.linalg.norm(xy - origin[:2], axis=1)
    ii, jj = np.triu_indices(n, k=1)
    d = pdist(xy) / np.maximum(base_m, spacing_factor * angular_step_rad * 0.5 * (r[ii] + r[jj]))
    lab = fcluster(linkage(d, method="single"), t=1.0, criterion="distance")
    _, first, inv = np.unique(lab, return_index=True, return_inverse=True)
    rank = np.empty(first.size, np.int64)
    rank[np.argsort(first)] = np.arange(first.size)
    return rank[inv]
