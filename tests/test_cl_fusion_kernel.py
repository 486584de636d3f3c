"""The compiled association / fusion kernels (`central_layer.fusion_kernel`) against numpy references."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from central_layer import fusion_kernel as K
from central_layer.association import (
    _BIG,
    cluster_across_nodes,
    cluster_rows,
    cluster_rows_reference,
    gated_assignment,
    gated_costs,
    mahalanobis_cost,
)
from central_layer.fusion import _floor_cov


def _covs(rng, n, scale=0.05):
    A = rng.normal(size=(n, 2, 2)) * scale
    return A @ np.swapaxes(A, 1, 2) + 0.2 * scale**2 * np.eye(2)


@pytest.mark.parametrize("seed", range(5))
def test_gated_costs_equal_the_numpy_cost_and_gate(seed):
    rng = np.random.default_rng(seed)
    N, M = rng.integers(1, 9, 2)
    pa, pb = rng.uniform(0, 2, (N, 2)), rng.uniform(0, 2, (M, 2))
    Ca, Cb = _covs(rng, N), _covs(rng, M)
    Ca[0] = 0.0  # a degenerate pair covariance only if both are zero: det floored at 1e-18
    Cb[0] = 0.0
    ca, cb = rng.integers(0, 2, N), rng.integers(0, 2, M)
    cost, adm = gated_costs(pa, Ca, ca, pb, Cb, cb, gate_chi2=13.8, gate_m=0.8)
    d2, logdet = mahalanobis_cost(pa, Ca, pb, Cb)
    dist = np.hypot(pa[:, None, 0] - pb[None, :, 0], pa[:, None, 1] - pb[None, :, 1])
    ref_adm = (d2 <= 13.8) & (dist <= 0.8) & (ca[:, None] == cb[None, :])
    np.testing.assert_allclose(cost, d2 + logdet, rtol=1e-12, atol=1e-12)
    assert np.array_equal(adm, ref_adm)
    assert adm.any() or not ref_adm.any()


@pytest.mark.parametrize("seed", range(5))
def test_gated_assignment_keeps_exactly_the_admissible_optimal_pairs(seed):
    rng = np.random.default_rng(seed)
    N, M = rng.integers(1, 9, 2)
    cost = rng.uniform(0, 10, (N, M))
    adm = rng.random((N, M)) < 0.5
    a = gated_assignment(cost, adm)
    r, c = linear_sum_assignment(np.where(adm, cost, _BIG))
    ok = adm[r, c]
    assert a.pairs.tolist() == np.stack([r[ok], c[ok]], 1).tolist()
    assert a.unmatched_rows.tolist() == sorted(set(range(N)) - set(r[ok].tolist()))
    assert a.unmatched_cols.tolist() == sorted(set(range(M)) - set(c[ok].tolist()))


def _scene(rng, n_nodes=4, n_obj=8):
    """n_nodes noisy views of n_obj objects of two classes (each node misses some, adds clutter)."""
    truth = rng.uniform(0, 6, (n_obj, 2))
    cls_t = rng.integers(0, 2, n_obj)
    pos, cov, cls, sizes = [], [], [], []
    for _ in range(n_nodes):
        seen = np.flatnonzero(rng.random(n_obj) < 0.8)
        clutter = rng.integers(0, 2)
        p = np.concatenate([truth[seen] + rng.normal(0, 0.05, (seen.size, 2)), rng.uniform(0, 6, (clutter, 2))])
        pos.append(p)
        cov.append(_covs(rng, p.shape[0]))
        cls.append(np.concatenate([cls_t[seen], rng.integers(0, 2, clutter)]))
        sizes.append(p.shape[0])
    return pos, cov, cls, np.concatenate([[0], np.cumsum(sizes)])


@pytest.mark.parametrize("seed", range(8))
def test_compiled_clustering_equals_the_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    pos, cov, cls, offs = _scene(rng, n_nodes=int(rng.integers(1, 5)))
    if seed == 3:  # a node with no detections in the middle
        pos[0], cov[0], cls[0] = np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0, int)
        offs = np.concatenate([[0], np.cumsum([p.shape[0] for p in pos])])
    args = np.concatenate(pos), np.concatenate(cov), np.concatenate(cls), offs
    got = cluster_rows(*args, gate_chi2=13.8, gate_m=0.8)
    ref = cluster_rows_reference(*args, gate_chi2=13.8, gate_m=0.8)
    assert np.array_equal(got.cid, ref.cid) and np.array_equal(got.cls, ref.cls)
    assert (got.cid >= 0).all() and got.n == ref.n
    np.testing.assert_allclose(got.position, ref.position, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got.cov, ref.cov, rtol=1e-12, atol=1e-15)
    # the list form: every detection once, at most one per node per cluster, classes agree
    cl = cluster_across_nodes(pos, cov, cls, gate_chi2=13.8, gate_m=0.8)
    assert sorted(m for c in cl for m in c) == sorted((k, i) for k in range(len(pos)) for i in range(pos[k].shape[0]))
    for c in cl:
        assert len({k for k, _ in c}) == len(c)
        assert len({int(cls[k][i]) for k, i in c}) == 1


def test_detection_rows_floor_the_covariances():
    rng = np.random.default_rng(0)
    n = 7
    pose = rng.normal(size=(n, 3))
    pose_cov = rng.normal(size=(n, 3, 3))
    pos, cov, yaw, yv = np.empty((n, 2)), np.empty((n, 2, 2)), np.empty(n), np.empty(n)
    K.detection_rows(pose, pose_cov, 0.04**2, 0.08**2, pos, cov, yaw, yv)
    assert np.array_equal(pos, pose[:, :2]) and np.array_equal(yaw, pose[:, 2])
    np.testing.assert_allclose(cov, _floor_cov(pose_cov[:, :2, :2], 0.04), rtol=0, atol=1e-15)
    np.testing.assert_allclose(yv, pose_cov[:, 2, 2] + 0.08**2, rtol=0, atol=1e-15)


def test_cluster_sums_equal_one_hot_products():
    rng = np.random.default_rng(1)
    n, N = 30, 9
    cid = np.concatenate([np.arange(N), rng.integers(0, N, n - N)])
    rng.shuffle(cid)
    yaw, yv, score = rng.uniform(-3, 3, n), rng.uniform(0.01, 1, n), rng.random(n)
    views = rng.random(n) < 0.7
    out = [np.empty(N) for _ in range(4)] + [np.empty(N, np.int64) for _ in range(3)]
    K.cluster_sums(yaw, yv, score, cid, views, *out)
    ws, wc, wsum, best, count, first, viewless = out
    onehot = np.zeros((N, n))
    onehot[cid, np.arange(n)] = 1.0
    w = 1.0 / yv
    np.testing.assert_allclose(ws, onehot @ (w * np.sin(yaw)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(wc, onehot @ (w * np.cos(yaw)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(wsum, onehot @ w, rtol=1e-12)
    assert np.array_equal(best, [score[cid == c].max() for c in range(N)])
    assert np.array_equal(count, onehot.sum(1)) and np.array_equal(viewless, onehot @ ~views)
    assert np.array_equal(first, [np.flatnonzero(cid == c)[0] for c in range(N)])


def test_frame_rows_layout():
    n_p, n_r = np.array([2, 0, 3, 1]), np.array([1, 2, 0, 0])
    hv = np.array([True, False, True, True])
    n = int(n_p.sum() + n_r.sum())
    offs, node, person = np.empty(5, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    prow, views = np.empty(n, bool), np.empty(n, bool)
    K.frame_rows(n_p, n_r, hv, offs, prow, node, person, views)
    assert offs.tolist() == [0, 3, 5, 8, 9]
    assert prow.tolist() == [True, True, False, False, False, True, True, True, True]
    assert node.tolist() == [0, 0, 0, 1, 1, 2, 2, 2, 3]
    assert person.tolist() == [0, 1, -1, -1, -1, 2, 3, 4, 5]
    assert views.tolist() == [True] * 3 + [False] * 2 + [True] * 4


def test_member_means_average_the_members():
    rng = np.random.default_rng(2)
    q_of = np.array([0, 1, -1, 1, 0, 2, -1, 1])
    joints, stature = rng.normal(size=(8, 17, 3)), rng.uniform(1.5, 1.9, 8)
    init, st = np.empty((4, 17, 3)), np.empty(4)  # person 3 has no member: zeros
    K.member_means(q_of, joints, stature, init, st)
    for q in range(4):
        sel = q_of == q
        ref_j = joints[sel].mean(0) if sel.any() else np.zeros((17, 3))
        np.testing.assert_allclose(init[q], ref_j, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(st[q], stature[sel].mean() if sel.any() else 0.0, rtol=1e-13)


@pytest.mark.parametrize("seed", range(6))
def test_disjoint_pairs_are_the_admissible_part_of_the_assignment(seed):
    """Disjoint admissible pairs (at most one per row and column) = the admissible pairs of the
    Hungarian assignment on the priced-out costs; any row or column with two gives -1."""
    rng = np.random.default_rng(seed)
    N, M = rng.integers(1, 9, 2)
    cost = rng.normal(0, 5, (N, M))
    adm = np.zeros((N, M), bool)
    perm_r, perm_c = rng.permutation(N), rng.permutation(M)
    k = int(rng.integers(0, min(N, M) + 1))
    adm[perm_r[:k], perm_c[:k]] = True
    rows, cols = np.empty(min(N, M), np.int64), np.empty(min(N, M), np.int64)
    got = K.disjoint_pairs(adm, rows, cols)
    r, c = linear_sum_assignment(np.where(adm, cost, _BIG))
    keep = adm[r, c]
    assert got == k
    assert rows[:k].tolist() == r[keep].tolist() and cols[:k].tolist() == c[keep].tolist()
    assert np.array_equal(np.flatnonzero(adm.ravel()), rows[:k] * M + cols[:k])  # row-major order
    if k and M > 1:  # a second admissible entry in a row: not disjoint
        adm[perm_r[0], (perm_c[0] + 1) % M] = True
        assert K.disjoint_pairs(adm, rows, cols) == -1
        adm[perm_r[0], (perm_c[0] + 1) % M] = False
    if k and N > 1:  # ... or in a column
        adm[(perm_r[0] + 1) % N, perm_c[0]] = True
        assert K.disjoint_pairs(adm, rows, cols) == -1


def test_skeleton_poses_equal_the_hip_midpoint_and_the_edge_yaw():
    """`skeleton_poses` against numpy: the hip midpoint and `yaw_of_map` (the edge node's torso yaw)
    with the all-joints map; non-finite skeletons or Cov_F give the zeroed skeleton's pose."""
    from edge_node.pose.yaw import ALL_VALID_MAP, yaw_of_map
    from schemas.skeleton import L_HIP, R_HIP

    rng = np.random.default_rng(3)
    Q = 9
    joints = rng.normal(size=(Q, 17, 3))
    joints[1] = 0.0  # degenerate torso: F = 0, not usable
    A = rng.normal(size=(Q, 2, 2)) * 0.1
    cov = A @ np.swapaxes(A, 1, 2)
    cov[2] *= 1e-12  # variance clipped at 1e-6
    cov[3] *= 1e6  # ... and at pi^2
    joints[4, 7, 1] = np.nan
    cov[5, 0, 1] = np.inf
    L = np.repeat(ALL_VALID_MAP[None], Q, 0)
    for has_cov in (True, False):
        finite, pos, yaw, var = np.empty(Q, bool), np.empty((Q, 2)), np.empty(Q), np.empty(Q)
        K.skeleton_poses(joints, has_cov, cov, np.array(ALL_VALID_MAP), L_HIP, R_HIP, finite, pos, yaw, var)
        fin = np.isfinite(joints).all(axis=(1, 2)) & (np.isfinite(cov).all(axis=(1, 2)) | (not has_cov))
        assert finite.tolist() == fin.tolist()
        zj = np.where(fin[:, None, None], joints, 0.0)
        ref_y, ref_v = yaw_of_map(L, zj, np.where(fin[:, None, None], cov, 1.0) if has_cov else None)
        np.testing.assert_allclose(pos, 0.5 * (zj[:, L_HIP, :2] + zj[:, R_HIP, :2]), rtol=0, atol=0)
        np.testing.assert_allclose(yaw, ref_y, rtol=0, atol=1e-12)
        np.testing.assert_allclose(var, ref_v, rtol=1e-10, atol=0)
    assert var[1] == np.pi**2 and yaw[1] == 0.0


def test_crowded_clustering_takes_the_assignment_and_equals_the_reference(monkeypatch):
    """Objects closer than the gate: competing pairs go back to `linear_sum_assignment` (the kernel
    merges only nodes with disjoint admissible pairs); the result still equals the reference."""
    import central_layer.association as assoc

    calls = []
    lsa = assoc.linear_sum_assignment
    monkeypatch.setattr(assoc, "linear_sum_assignment", lambda c: calls.append(c.shape) or lsa(c))
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        truth = rng.uniform(0, 0.6, (6, 2))
        pos = [truth + rng.normal(0, 0.05, truth.shape) for _ in range(4)]
        cov = [_covs(rng, 6, scale=0.1) for _ in range(4)]
        cls = [np.zeros(6, int)] * 4
        args = np.concatenate(pos), np.concatenate(cov), np.concatenate(cls), np.arange(0, 25, 6)
        got = cluster_rows(*args, gate_chi2=13.8, gate_m=0.8)
        ref = cluster_rows_reference(*args, gate_chi2=13.8, gate_m=0.8)
        assert np.array_equal(got.cid, ref.cid)
        np.testing.assert_allclose(got.position, ref.position, rtol=1e-12, atol=1e-12)
    assert calls  # the assignment was needed
