"""Data association: cross-node clustering of detections, and tracks to detections.

Both are Hungarian assignments (`scipy.optimize.linear_sum_assignment`) on
Mahalanobis costs with a chi-square gate, restricted to equal classes.

For two Gaussian position estimates a ~ N(p_a, C_a), b ~ N(p_b, C_b) of the
same object, the difference has covariance S = C_a + C_b and

    d^2 = (p_a - p_b)^T S^-1 (p_a - p_b) ~ chi2(2),

so a pair is admissible only if d^2 <= gate_chi2 (and, for cross-node pairs,
|p_a - p_b| <= gate_m). The assignment minimises the negative log-likelihood
cost d^2 + log det S over admissible pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

_BIG = 1.0e9


@dataclass(frozen=True)
class Assignment:
    """Matched index pairs and the unmatched rows / columns."""

    pairs: np.ndarray  # (K, 2) int: (row, col)
    unmatched_rows: np.ndarray  # (.,) int
    unmatched_cols: np.ndarray  # (.,) int


def mahalanobis_cost(pa: np.ndarray, Ca: np.ndarray, pb: np.ndarray, Cb: np.ndarray):
    """Pairwise d^2 (N, M) and log det S (N, M) for pa (N, 2), Ca (N, 2, 2), pb (M, 2), Cb (M, 2, 2)."""
    Ca, Cb = np.asarray(Ca, float), np.asarray(Cb, float)
    # S = Ca + Cb entry by entry as (N, M) planes
    a = Ca[:, None, 0, 0] + Cb[None, :, 0, 0]
    b = Ca[:, None, 0, 1] + Cb[None, :, 0, 1]
    c = Ca[:, None, 1, 0] + Cb[None, :, 1, 0]
    d = Ca[:, None, 1, 1] + Cb[None, :, 1, 1]
    det = a * d - b * c
    det = np.where(det > 1e-18, det, 1e-18)
    # S^-1 = [[d, -b], [-c, a]] / det
    dx = pa[:, None, 0] - pb[None, :, 0]  # (N, M)
    dy = pa[:, None, 1] - pb[None, :, 1]
    d2 = (d * dx * dx - (b + c) * dx * dy + a * dy * dy) / det
    return d2, np.log(det)


def gated_assignment(cost: np.ndarray, admissible: np.ndarray) -> Assignment:
    """Minimum-cost one-to-one assignment using only admissible entries of `cost (N, M)`."""
    n, m = cost.shape
    if n == 0 or m == 0:
        return Assignment(np.zeros((0, 2), int), np.arange(n), np.arange(m))
    c = np.where(admissible, cost, _BIG)
    rows, cols = linear_sum_assignment(c)
    ok = admissible[rows, cols]
    pairs = np.stack([rows[ok], cols[ok]], axis=1).astype(int)
    free_r = np.ones(n, bool)
    free_r[pairs[:, 0]] = False
    free_c = np.ones(m, bool)
    free_c[pairs[:, 1]] = False
    return Assignment(pairs, np.flatnonzero(free_r), np.flatnonzero(free_c))


def associate(
    pa: np.ndarray,
    Ca: np.ndarray,
    cls_a: np.ndarray,
    pb: np.ndarray,
    Cb: np.ndarray,
    cls_b: np.ndarray,
    *,
    gate_chi2: float,
    gate_m: float = np.inf,
) -> Assignment:
    """Gated Hungarian assignment of set a (N) to set b (M) by position and class."""
    pa, pb = np.asarray(pa, float).reshape(-1, 2), np.asarray(pb, float).reshape(-1, 2)
    if pa.shape[0] == 0 or pb.shape[0] == 0:
        return Assignment(np.zeros((0, 2), int), np.arange(pa.shape[0]), np.arange(pb.shape[0]))
    d2, logdet = mahalanobis_cost(pa, Ca, pb, Cb)
    dist = np.hypot(pa[:, None, 0] - pb[None, :, 0], pa[:, None, 1] - pb[None, :, 1])  # (N, M)
    admissible = (d2 <= gate_chi2) & (dist <= gate_m) & (np.asarray(cls_a)[:, None] == np.asarray(cls_b)[None, :])
    return gated_assignment(d2 + logdet, admissible)


def cluster_across_nodes(
    positions: list[np.ndarray],
    covs: list[np.ndarray],
    classes: list[np.ndarray],
    *,
    gate_chi2: float,
    gate_m: float,
) -> list[list[tuple[int, int]]]:
    """Group detections of several nodes that are the same object.

    positions[k] (N_k, 2), covs[k] (N_k, 2, 2), classes[k] (N_k,) of node k.
    Returns clusters as lists of (node index k, detection index); each cluster
    holds at most one detection per node (a node has already fused its own
    cameras). Nodes are merged one at a time: Hungarian assignment of the
    node's detections to the clusters so far, the cluster represented by the
    information-weighted mean of its members, C = (sum C_i^-1)^-1,
    p = C sum C_i^-1 p_i.
    """
    clusters: list[list[tuple[int, int]]] = []
    total = sum(int(np.shape(p)[0]) for p in positions)
    # information form of every cluster (rows 0..nc-1 in use): sum C_i^-1 (., 2, 2), sum C_i^-1 p_i (., 2)
    c_info = np.zeros((total, 2, 2))
    c_infop = np.zeros((total, 2))
    c_cls = np.zeros(total, np.int64)
    nc = 0
    c_pos = c_cov = None
    for k, (p, C, cl) in enumerate(zip(positions, covs, classes)):
        p = np.asarray(p, float).reshape(-1, 2)
        C = np.asarray(C, float).reshape(-1, 2, 2)
        cl = np.asarray(cl).reshape(-1)
        if p.shape[0] == 0:
            continue
        info = inv2(C)  # (N_k, 2, 2)
        infop = _matvec2(info, p)  # C^-1 p (N_k, 2)
        if nc:
            a = associate(c_pos, c_cov, c_cls[:nc], p, C, cl, gate_chi2=gate_chi2, gate_m=gate_m)
            r, j, new = a.pairs[:, 0], a.pairs[:, 1], a.unmatched_cols
            for rr, jj in zip(r.tolist(), j.tolist()):
                clusters[rr].append((k, jj))
            # a cluster gets at most one detection per node: the rows r are distinct
            c_info[r] += info[j]
            c_infop[r] += infop[j]
        else:
            new = np.arange(p.shape[0])
        clusters.extend([(k, jj)] for jj in new.tolist())
        m = new.size
        c_info[nc:nc + m] = info[new]
        c_infop[nc:nc + m] = infop[new]
        c_cls[nc:nc + m] = cl[new]
        nc += m
        # cluster estimate: C = (sum C_i^-1)^-1, p = C sum C_i^-1 p_i
        c_cov = inv2(c_info[:nc])
        c_pos = _matvec2(c_cov, c_infop[:nc])
    return clusters


def _matvec2(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """M x for 2x2 matrices M (N, 2, 2) and vectors x (N, 2) -> (N, 2)."""
    out = np.empty_like(x)
    out[:, 0] = M[:, 0, 0] * x[:, 0] + M[:, 0, 1] * x[:, 1]
    out[:, 1] = M[:, 1, 0] * x[:, 0] + M[:, 1, 1] * x[:, 1]
    return out


def inv2(C: np.ndarray) -> np.ndarray:
    """Inverse of 2x2 matrices C (..., 2, 2): [[d, -b], [-c, a]] / (a d - b c)."""
    a, b, c, d = C[..., 0, 0], C[..., 0, 1], C[..., 1, 0], C[..., 1, 1]
    det = a * d - b * c
    out = np.empty_like(C)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = d / det, -b / det, -c / det, a / det
    return out
