"""Synthetic cross-node detection scenes shared by tests/test_cl_fusion_kernel.py and
tests/test_kernel_specs.py."""

import numpy as np

from central_layer.association import cluster_rows


def covs(rng, n, scale=0.05):
    """n random positive definite 2x2 covariances (n, 2, 2) of about scale^2."""
    A = rng.normal(size=(n, 2, 2)) * scale
    return A @ np.swapaxes(A, 1, 2) + 0.2 * scale**2 * np.eye(2)


def scene(rng, n_nodes=4, n_obj=8):
    """n_nodes noisy views of n_obj objects of two classes (each node misses some, adds clutter)."""
    truth = rng.uniform(0, 6, (n_obj, 2))
    cls_t = rng.integers(0, 2, n_obj)
    pos, cov, cls, sizes = [], [], [], []
    for _ in range(n_nodes):
        seen = np.flatnonzero(rng.random(n_obj) < 0.8)
        clutter = rng.integers(0, 2)
        p = np.concatenate([truth[seen] + rng.normal(0, 0.05, (seen.size, 2)), rng.uniform(0, 6, (clutter, 2))])
        pos.append(p)
        cov.append(covs(rng, p.shape[0]))
        cls.append(np.concatenate([cls_t[seen], rng.integers(0, 2, clutter)]))
        sizes.append(p.shape[0])
    return pos, cov, cls, np.concatenate([[0], np.cumsum(sizes)])


def crowded_scene(rng):
    """4 nodes' views of 6 objects of one class within 0.6 m: (pos, cov, cls, offs) rows."""
    truth = rng.uniform(0, 0.6, (6, 2))
    pos = [truth + rng.normal(0, 0.05, truth.shape) for _ in range(4)]
    cov = [covs(rng, 6, scale=0.1) for _ in range(4)]
    cls = [np.zeros(6, int)] * 4
    return np.concatenate(pos), np.concatenate(cov), np.concatenate(cls), np.arange(0, 25, 6)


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
    p = C sum C_i^-1 p_i (`cluster_rows`).
    """
    sizes = [int(np.shape(p)[0]) for p in positions]
    if not sum(sizes):
        return []
    offs = np.concatenate([[0], np.cumsum(sizes)])
    cl = cluster_rows(
        np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in positions]),
        np.concatenate([np.asarray(C, float).reshape(-1, 2, 2) for C in covs]),
        np.concatenate([np.asarray(c).reshape(-1) for c in classes]),
        offs, gate_chi2=gate_chi2, gate_m=gate_m,
    )
    clusters: list[list[tuple[int, int]]] = [[] for _ in range(cl.n)]
    node = np.repeat(np.arange(len(sizes)), sizes)
    for n, (c, k) in enumerate(zip(cl.cid.tolist(), node.tolist())):
        clusters[c].append((k, n - int(offs[k])))
    return clusters
