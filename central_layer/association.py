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

from central_layer import fusion_kernel as _kernel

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
    det = np.where(det > _kernel.DET_FLOOR, det, _kernel.DET_FLOOR)
    # S^-1 = [[d, -b], [-c, a]] / det
    dx = pa[:, None, 0] - pb[None, :, 0]  # (N, M)
    dy = pa[:, None, 1] - pb[None, :, 1]
    d2 = (d * dx * dx - (b + c) * dx * dy + a * dy * dy) / det
    return d2, np.log(det)


def gated_costs(pa, Ca, cls_a, pb, Cb, cls_b, *, gate_chi2: float, gate_m: float = np.inf):
    """Costs d^2 + log det S (N, M) and the gate (N, M) of pa (N, 2), Ca (N, 2, 2), cls_a (N,) against
    pb (M, 2), Cb (M, 2, 2), cls_b (M,): admissible = d^2 <= gate_chi2, |p_a - p_b| <= gate_m and
    equal classes (compiled: `fusion_kernel.gated_costs`, the same arithmetic as `mahalanobis_cost`)."""
    pa, pb = _rows2(pa), _rows2(pb)
    cost = np.empty((pa.shape[0], pb.shape[0]))
    admissible = np.empty(cost.shape, bool)
    _kernel.gated_costs(pa, _rows22(Ca), _classes(cls_a), pb, _rows22(Cb), _classes(cls_b), float(gate_chi2),
                        float(gate_m), cost, admissible)
    return cost, admissible


def _hungarian(cost: np.ndarray, admissible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost assignment rows (K,), cols (K,) int64 of cost (N, M) with the inadmissible
    entries priced out (_BIG); the caller keeps only its admissible pairs.

    When the admissible pairs are disjoint (the usual instant: well separated objects), they are
    the admissible part of the assignment without solving it (`fusion_kernel.disjoint_pairs`);
    admissible (N, M) must then be a C-contiguous bool array."""
    k_max = min(admissible.shape)
    rows, cols = np.empty(k_max, np.int64), np.empty(k_max, np.int64)
    k = _kernel.disjoint_pairs(admissible, rows, cols)
    if k >= 0:
        return rows[:k], cols[:k]
    rows, cols = linear_sum_assignment(np.where(admissible, cost, _BIG))
    return rows.astype(np.int64, copy=False), cols.astype(np.int64, copy=False)


def gated_assignment(cost: np.ndarray, admissible: np.ndarray) -> Assignment:
    """Minimum-cost one-to-one assignment using only admissible entries of `cost (N, M)`."""
    n, m = cost.shape
    if n == 0 or m == 0:
        return Assignment(np.zeros((0, 2), np.int64), np.arange(n), np.arange(m))
    admissible = np.ascontiguousarray(admissible, bool)
    rows, cols = _hungarian(cost, admissible)
    pairs = np.empty((rows.shape[0], 2), np.int64)
    free_r, free_c = np.empty(n, bool), np.empty(m, bool)
    k = _kernel.split_assignment(rows, cols, admissible, pairs, free_r, free_c)
    return Assignment(pairs[:k], np.flatnonzero(free_r), np.flatnonzero(free_c))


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
    cost, admissible = gated_costs(pa, Ca, cls_a, pb, Cb, cls_b, gate_chi2=gate_chi2, gate_m=gate_m)
    return gated_assignment(cost, admissible)


def associate_tracks(x: np.ndarray, P: np.ndarray, pos: np.ndarray, cov: np.ndarray, cls: np.ndarray, c: int, *,
                     gate_chi2: float) -> tuple[np.ndarray, np.ndarray]:
    """`associate` of K tracks to the detections of class c: the matched track rows (k,) and
    detection rows (k,) (indices into all D detections; C-contiguous int64).

    Tracks: positions x[:, :2] and covariances P[:, :2, :2] of states x (K, n), P (K, n, n);
    detections pos (D, 2), cov (D, 2, 2), cls (D,); the gate is d^2 <= gate_chi2 only (no distance
    gate). When the admissible pairs are disjoint (the usual step), they are the matches
    (`fusion_kernel.disjoint_track_pairs`, one pass without forming the class's arrays); else
    `associate` on the class's detections.
    """
    K = int(np.shape(x)[0])
    x_, P_ = _writeable(np.ascontiguousarray(x, float)), _writeable(np.ascontiguousarray(P, float))
    rows, cols = np.empty(K, np.int64), np.empty(K, np.int64)
    k = _kernel.disjoint_track_pairs(x_, P_, _rows2(pos), _rows22(cov), _classes(cls), int(c), float(gate_chi2), rows,
                                     cols)
    if k >= 0:
        return rows[:k], cols[:k]
    di = np.flatnonzero(np.asarray(cls) == c)
    a = associate(x_[:, :2], P_[:, :2, :2], np.zeros(K), np.asarray(pos)[di], np.asarray(cov)[di], np.zeros(di.size),
                  gate_chi2=gate_chi2)
    return a.pairs[:, 0].copy(), di[a.pairs[:, 1]]


@dataclass(frozen=True)
class Clusters:
    """Detections grouped into objects: cid (n,) the cluster of each detection row, and per cluster
    (N,) its information-weighted estimate position (N, 2), cov (N, 2, 2) and its class cls (N,)."""

    cid: np.ndarray
    position: np.ndarray
    cov: np.ndarray
    cls: np.ndarray

    @property
    def n(self) -> int:
        return int(self.cls.shape[0])


def cluster_rows(pos: np.ndarray, cov: np.ndarray, cls: np.ndarray, offs: np.ndarray, *, gate_chi2: float,
                 gate_m: float) -> Clusters:
    """Group the detections of several nodes that are the same object (each cluster holds at most one
    detection per node: a node has already fused its own cameras).

    pos (n, 2), cov (n, 2, 2), cls (n,): every node's detections as rows, node k's are the rows
    offs[k]..offs[k+1]-1 (offs (K + 1,)). Node by node: Hungarian assignment of its detections to
    the clusters so far (`fusion_kernel.gated_costs`, as in `associate`), then
    (`fusion_kernel.merge_node`) the matched detections join their cluster, the others open new
    clusters in row order, and every cluster's information form and estimate is updated:

        Lambda = sum_i C_i^-1,  eta = sum_i C_i^-1 p_i,  C = Lambda^-1,  p = C eta.

    The nodes whose admissible pairs are disjoint (their matches without an assignment problem,
    `_hungarian`) are merged in one kernel call (`fusion_kernel.merge_disjoint_nodes`); only a node
    with competing pairs returns here for `linear_sum_assignment`.
    """
    pos, cov, cls = _rows2(pos), _rows22(cov), _classes(cls)
    gate_chi2, gate_m = float(gate_chi2), float(gate_m)
    n = pos.shape[0]
    info, infop = np.empty((n, 2, 2)), np.empty((n, 2))
    _kernel.information(cov, pos, info, infop)
    c_info, c_infop = np.zeros((n, 2, 2)), np.zeros((n, 2))
    c_cls = np.zeros(n, np.int64)
    c_pos, c_cov = np.zeros((n, 2)), np.zeros((n, 2, 2))
    cid = np.full(n, -1, np.int64)
    offs = np.ascontiguousarray(offs, np.int64)
    nc, k, K = np.zeros(1, np.int64), 0, len(offs) - 1
    while True:
        # the nodes whose matches are the disjoint admissible pairs, in one kernel call
        k = _kernel.merge_disjoint_nodes(pos, cov, cls, offs, k, gate_chi2, gate_m, info, infop, c_info, c_infop,
                                         c_cls, c_pos, c_cov, cid, nc)
        if k == K:
            break
        # node k needs the assignment (`_hungarian`)
        a, b, n0 = int(offs[k]), int(offs[k + 1]), int(nc[0])
        cost, adm = np.empty((n0, b - a)), np.empty((n0, b - a), bool)
        _kernel.gated_costs(c_pos[:n0], c_cov[:n0], c_cls[:n0], pos[a:b], cov[a:b], cls[a:b], gate_chi2, gate_m,
                            cost, adm)
        rows, cols = _hungarian(cost, adm)
        nc[0] = _kernel.merge_node(rows, cols, adm, a, info, infop, cls, c_info, c_infop, c_cls, c_pos, c_cov, cid, n0)
        k += 1
    n_c = int(nc[0])
    return Clusters(cid, c_pos[:n_c], c_cov[:n_c], c_cls[:n_c])


def _writeable(a: np.ndarray) -> np.ndarray:
    """a, or a copy of it if it is read-only (the kernels' signatures take writeable arrays)."""
    return a if a.flags.writeable else a.copy()


def _rows2(x) -> np.ndarray:
    """x as a C-contiguous writeable float (N, 2) array."""
    return _writeable(np.ascontiguousarray(x, float).reshape(-1, 2))


def _rows22(x) -> np.ndarray:
    """x as a C-contiguous writeable float (N, 2, 2) array."""
    return _writeable(np.ascontiguousarray(x, float).reshape(-1, 2, 2))


def _classes(c) -> np.ndarray:
    """Class labels (N,) as a C-contiguous writeable int64 array."""
    return _writeable(np.ascontiguousarray(c, np.int64).reshape(-1))
