"""Cross-node association, gating, and the exact merge of Gaussian constraints."""

import numpy as np

from central_layer.association import associate, mahalanobis_cost
from tests.fusion_cases import cluster_across_nodes
from tests.reference.fusion_kernel_spec import combine_gaussians, info_fuse


def test_mahalanobis_cost_matches_direct_formula():
    rng = np.random.default_rng(0)
    pa, pb = rng.normal(size=(3, 2)), rng.normal(size=(4, 2))
    A = rng.normal(size=(3, 2, 2))
    B = rng.normal(size=(4, 2, 2))
    Ca = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(2)
    Cb = B @ np.swapaxes(B, 1, 2) + 0.1 * np.eye(2)
    d2, logdet = mahalanobis_cost(pa, Ca, pb, Cb)
    for i in range(3):
        for j in range(4):
            S = Ca[i] + Cb[j]
            d = pa[i] - pb[j]
            assert np.isclose(d2[i, j], d @ np.linalg.solve(S, d))
            assert np.isclose(logdet[i, j], np.log(np.linalg.det(S)))


def test_gate_rejects_far_pairs_and_other_classes():
    C = np.broadcast_to(np.eye(2) * 0.01, (2, 2, 2))
    a = associate(np.array([[0.0, 0.0], [5.0, 0.0]]), C, np.array([0, 0]),
                  np.array([[0.05, 0.0], [5.0, 0.0]]), C, np.array([0, 1]), gate_chi2=13.8)
    assert a.pairs.tolist() == [[0, 0]]  # second pair: same place, different class
    assert a.unmatched_rows.tolist() == [1] and a.unmatched_cols.tolist() == [1]
    far = associate(np.array([[0.0, 0.0]]), C[:1], np.array([0]), np.array([[0.8, 0.0]]), C[:1], np.array([0]),
                    gate_chi2=13.8)
    assert far.pairs.shape[0] == 0  # d^2 = 0.64 / 0.02 = 32 > 13.8


def test_hungarian_finds_the_global_optimum():
    # greedy nearest-first would pair (0, 0) and leave 1 with a far partner
    C = np.broadcast_to(np.eye(2) * 0.05, (2, 2, 2))
    pa = np.array([[0.0, 0.0], [0.5, 0.0]])
    pb = np.array([[0.25, 0.0], [-0.3, 0.0]])
    a = associate(pa, C, np.zeros(2), pb, C, np.zeros(2), gate_chi2=100.0)
    assert sorted(map(tuple, a.pairs.tolist())) == [(0, 1), (1, 0)]


def test_clusters_hold_one_detection_per_node():
    C = np.broadcast_to(np.eye(2) * 0.01, (3, 2, 2))
    p1 = np.array([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
    p2 = np.array([[0.05, 0.0], [4.02, 0.03]])
    p3 = np.array([[2.03, -0.02], [9.0, 0.0]])
    cl = cluster_across_nodes([p1, p2, p3], [C, C[:2], C[:2]], [np.zeros(3), np.zeros(2), np.zeros(2)],
                              gate_chi2=13.8, gate_m=0.8)
    sets = sorted(sorted(c) for c in cl)
    assert sets == [[(0, 0), (1, 0)], [(0, 1), (2, 0)], [(0, 2), (1, 1)], [(2, 1)]]
    for c in cl:
        nodes = [k for k, _ in c]
        assert len(nodes) == len(set(nodes))


def test_combined_gaussian_is_the_exact_sum_of_quadratic_forms():
    rng = np.random.default_rng(1)
    K = 3
    mean = rng.normal(size=(K, 17, 3))
    A = rng.normal(size=(K, 17, 3, 3))
    cov = A @ np.swapaxes(A, -1, -2) + 0.05 * np.eye(3)
    valid = rng.random((K, 17)) < 0.7
    mu, C, v = combine_gaussians(mean, cov, valid)
    for _ in range(5):
        p = rng.normal(size=(17, 3))
        # sum_k valid (p - mu_k)^T S_k^-1 (p - mu_k) - (p - mu)^T C^-1 (p - mu) is constant in p
        def lhs(p):
            d = p[None] - mean
            return np.einsum("kja,kjab,kjb->kj", d, np.linalg.inv(cov), d) * valid

        def rhs(p):
            d = p - mu
            return np.einsum("ja,jab,jb->j", d, np.linalg.inv(C), d) * v

        q = rng.normal(size=(17, 3))
        assert np.allclose((lhs(p).sum(0) - rhs(p)), (lhs(q).sum(0) - rhs(q)), rtol=1e-6, atol=1e-5)


def test_information_fusion_is_tighter_than_each_input():
    p = np.array([[0.0, 0.0], [0.1, 0.0]])
    C = np.array([np.diag([0.04, 0.01]), np.diag([0.01, 0.04])])
    m, Cf = info_fuse(p, C)
    assert np.all(np.linalg.eigvalsh(C[0] - Cf) > 0) and np.all(np.linalg.eigvalsh(C[1] - Cf) > 0)
    assert 0.0 < m[0] < 0.1


def test_multiview_fusion_uses_every_view_and_beats_each_node():
    """4 nodes x 10 people: one fused detection per person, from the edge solver over all views."""
    from bench.timing_fusion import synthetic_frames
    from central_layer.fusion import FusionParams, fuse_frames

    rng = np.random.default_rng(0)
    pos = np.stack([np.linspace(1.0, 14.0, 10), np.tile([-0.8, 0.8], 5)], -1)
    yaw = np.where(np.arange(10) % 2 == 0, 0.0, np.pi)
    frames = synthetic_frames(0.0, pos, yaw, rng)
    det = fuse_frames(frames, [0.0] * len(frames), FusionParams())
    assert det.n == 10
    assert all(len(m) == 4 for m in det.members)
    order = np.argsort(det.position[:, 0])
    err = np.linalg.norm(det.position[order] - pos, axis=1)
    node_err = np.mean([np.linalg.norm(f.pose[:, :2] - pos, axis=1).mean() for f in frames])
    assert err.max() < 0.05 and err.mean() < node_err
    dyaw = np.abs(np.angle(np.exp(1j * (det.yaw[order] - yaw))))
    assert np.all(dyaw < np.radians(15))
    assert det.joints_valid.any(axis=1).all()  # fused skeletons came back from the solver
