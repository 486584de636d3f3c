"""The association / fusion cores around the compiled kernels (`central_layer.fusion_kernel`): assignment
properties and fuse_frames (each kernel against its numpy specification: tests/test_kernel_specs.py)."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from central_layer import fusion_kernel as K
from central_layer.association import (
    _BIG,
    cluster_rows,
    gated_assignment,
)
from tests.fusion_cases import covs as _covs
from tests.fusion_cases import crowded_scene
from tests.reference.fusion_kernel_spec import floor_cov as _floor_cov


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


def test_crowded_clustering_takes_the_assignment(monkeypatch):
    """Objects closer than the gate: competing pairs go back to `linear_sum_assignment` (the kernel
    merges only nodes with disjoint admissible pairs; these scenes are cases of the clustering's
    spec pair in tests/test_kernel_specs.py)."""
    import central_layer.association as assoc

    calls = []
    lsa = assoc.linear_sum_assignment
    monkeypatch.setattr(assoc, "linear_sum_assignment", lambda c: calls.append(c.shape) or lsa(c))
    for seed in range(6):
        args = crowded_scene(np.random.default_rng(100 + seed))
        got = cluster_rows(*args, gate_chi2=13.8, gate_m=0.8)
        assert (got.cid >= 0).all()
    assert calls  # the assignment was needed


def _track_scene(rng, crowded):
    """Tracks (states (K, 5), covariances (K, 5, 5)) and detections of two classes: well separated
    (at most one detection near each track), or crowded (two detections of class 0 near each)."""
    K_ = int(rng.integers(1, 8))
    x = np.zeros((K_, 5))
    x[:, :2] = rng.uniform(0, 0.5 if crowded else 30.0, (K_, 2))
    A = rng.normal(size=(K_, 5, 5)) * 0.1
    P = A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(5)
    near = np.arange(2 * K_) % K_ if crowded else rng.permutation(K_)[: rng.integers(0, K_ + 1)]
    pos = x[near, :2] + rng.normal(0, 0.02, (near.size, 2))
    cls = np.zeros(near.size, np.int64) if crowded else rng.integers(0, 2, near.size)
    return x, P, pos, _covs(rng, near.size, scale=0.1), cls


@pytest.mark.parametrize("seed", range(8))
def test_associate_tracks_equals_associate_on_the_class(seed):
    """`associate_tracks` = `associate` of the tracks' positions to the detections of one class (no
    distance gate), both when its kernel takes the disjoint admissible pairs and when it falls back
    to the assignment (crowded)."""
    from central_layer.association import associate, associate_tracks

    rng = np.random.default_rng(seed)
    crowded = seed % 2 == 1
    x, P, pos, cov, cls = _track_scene(rng, crowded)
    for c in (0, 1):
        rows, cols = associate_tracks(x, P, pos, cov, cls, c, gate_chi2=13.8)
        di = np.flatnonzero(cls == c)
        a = associate(x[:, :2], P[:, :2, :2], np.zeros(len(x)), pos[di], cov[di], np.zeros(di.size),
                      gate_chi2=13.8)
        assert rows.tolist() == a.pairs[:, 0].tolist() and cols.tolist() == di[a.pairs[:, 1]].tolist()
        assert rows.flags.c_contiguous and cols.flags.c_contiguous
        k = K.disjoint_track_pairs(x, P, pos, cov, cls, c, 13.8, np.empty(len(x), np.int64),
                                   np.empty(len(x), np.int64))
        assert k == (-1 if crowded and c == 0 else rows.size)  # the kernel's pairs, or the assignment's


def test_fuse_frames_members_are_the_rows_of_each_cluster():
    """`Detections.members` (built on first use): per fused detection, its node detections in row
    order with their node, corrected stamp, position and floored covariance."""
    from bench.timing_fusion import N_PEOPLE, synthetic_frames
    from central_layer.fusion import fuse_frames
    from central_layer.tracker import fusion_params
    from schemas.config.tracking import TrackerConfig

    rng = np.random.default_rng(4)
    p0 = np.stack([np.linspace(1.0, 14.0, N_PEOPLE), np.zeros(N_PEOPLE)], -1)
    frames = synthetic_frames(0.0, p0, np.zeros(N_PEOPLE), rng)[:3]
    frames[1] = frames[1].with_times(stamp=0.01)
    params = fusion_params(TrackerConfig())
    stamps = [0.0, 0.013, 0.004]
    det = fuse_frames(frames, stamps, params)
    assert len(det.members) == det.n == N_PEOPLE
    rows = [(f.node_id, stamps[k], f.pose[i, :2], f.pose_cov[i, :2, :2]) for k, f in enumerate(frames)
            for i in range(f.n_persons)]
    seen = []
    for ms in det.members:
        assert len(ms) == 3 and [m.node_id for m in ms] == ["isn1", "isn2", "isn3"]
        for m in ms:
            r = next(i for i, (node, _, p, _) in enumerate(rows)
                     if node == m.node_id and np.array_equal(p, m.position))
            assert m.stamp == rows[r][1] and isinstance(m.stamp, float)
            np.testing.assert_allclose(m.cov, _floor_cov(rows[r][3], params.pos_sigma_floor_m), rtol=0, atol=1e-15)
            seen.append(r)
    assert sorted(seen) == list(range(len(rows)))
    assert list(det.members) == [det.members[i] for i in range(det.n)]
