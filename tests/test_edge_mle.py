"""Pose MLE (paper eq. 7): derivatives, agreement with scipy, robustness, yaw."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from edge_node.pose import mle
from edge_node.pose.yaw import torso_yaw, yaw_map
from tests.pose_cases import instance as _instance
from tests.pose_cases import projection_cases as _projection_cases


def _problem(args):
    q = mle.quadratic_data(args["view_mean"], args["view_cov"], args["view_valid"], args["view_person"], 1,
                           args["lidar_mean"], args["lidar_cov"], args["lidar_valid"])
    return mle._Problem(q, args["bone_lengths"], args["bone_sigma"], args["init"], 0.5)


def test_gradient_and_exact_hessian_match_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(3):
        _, args = _instance(rng, n_views=2, lidar=True)
        prob = _problem(args)
        x = args["init"].reshape(1, -1) + rng.normal(0, 0.03, (1, 51))
        c, g, H = prob.derivatives(x, True)
        eps = 1e-6
        gfd = np.zeros(51)
        Hfd = np.zeros((51, 51))
        for i in range(51):
            e = np.zeros((1, 51))
            e[0, i] = eps
            gfd[i] = (prob.cost(x + e)[0] - prob.cost(x - e)[0]) / (2 * eps)
            Hfd[:, i] = (prob.derivatives(x + e, True)[1][0] - prob.derivatives(x - e, True)[1][0]) / (2 * eps)
        np.testing.assert_allclose(g[0], gfd, rtol=1e-5, atol=1e-4 * np.abs(g).max())
        np.testing.assert_allclose(H[0], Hfd, rtol=1e-5, atol=1e-6 * np.abs(H).max())
        # the guarded Hessian is positive definite even where the exact one is not
        _, _, Hg = prob.derivatives(x, False)
        assert np.linalg.eigvalsh(Hg[0])[0] > 0


def test_mle_cost_no_higher_than_scipy_least_squares_from_the_same_start():
    rng = np.random.default_rng(7)
    n, ok = 40, 0
    worst = []
    for k in range(n):
        _, args = _instance(rng, n_views=1 + k % 2, lidar=k % 3 == 0)
        res = mle.refine_poses(**args)
        fun, jac, x0, const = mle.least_squares_residuals(args)
        ls = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
        c_ls = mle.eq7_cost(ls.x.reshape(1, 17, 3), **{a: b for a, b in args.items() if a != "init"},
                            init=args["init"])[0]
        np.testing.assert_allclose(np.sum(fun(ls.x) ** 2) + const, c_ls, rtol=1e-9)
        rel = (res.cost[0] - c_ls) / abs(c_ls)
        worst.append(rel)
        ok += rel <= 1e-6
    assert ok >= 0.95 * n, f"only {ok}/{n} within 1e-6; worst {sorted(worst)[-3:]}"


def test_batched_equals_single_and_robust_to_dropped_joints():
    rng = np.random.default_rng(3)
    insts = [_instance(rng, n_views=1, drop=d) for d in (0.1, 0.5, 0.8)]
    cat = {k: np.concatenate([a[1][k] for a in insts]) for k in ("view_mean", "view_cov", "view_valid",
                                                                   "bone_lengths", "bone_sigma", "init")}
    res = mle.refine_poses(cat["view_mean"], cat["view_cov"], cat["view_valid"], np.arange(3), 3, None, None, None,
                           cat["bone_lengths"], cat["bone_sigma"], cat["init"])
    assert np.all(np.isfinite(res.joints)) and np.all(np.isfinite(res.covariance))
    for i, (truth, args) in enumerate(insts):
        single = mle.refine_poses(**args)
        np.testing.assert_allclose(res.joints[i], single.joints[0], atol=1e-6)
        np.testing.assert_array_equal(res.valid[i], args["view_valid"][0])
    # even with 80 % of joints dropped the hips stay near the truth
    hip = 0.5 * (res.joints[2, 11, :2] + res.joints[2, 12, :2])
    assert np.linalg.norm(hip - 0.5 * (insts[2][0][11, :2] + insts[2][0][12, :2])) < 0.5


def test_refine_rejects_bad_input():
    rng = np.random.default_rng(4)
    _, args = _instance(rng)
    bad = dict(args, view_mean=np.full_like(args["view_mean"], np.nan))
    with pytest.raises(ValueError, match="NaN"):
        mle.refine_poses(**bad)
    with pytest.raises(ValueError, match="view_person"):
        mle.refine_poses(**dict(args, view_person=np.array([3])))


def test_torso_yaw_of_a_rotated_template():
    yaws = np.array([0.3, -2.0, 3.0])
    from edge_node.pose.anthropometry import template_pose

    j = template_pose(np.full(3, 1.75), np.zeros((3, 2)), yaws)
    y, var = torso_yaw(j, np.ones((3, 17), bool))
    np.testing.assert_allclose(np.angle(np.exp(1j * (y - yaws))), 0, atol=1e-9)
    assert np.all(var > 0)
    y2, var2 = torso_yaw(j, np.zeros((3, 17), bool))
    np.testing.assert_allclose(var2, np.pi**2)


def test_elimination_structure_has_fill_only_where_needed():
    """Leaves first: every bone's block is in the factor, no fill outside the torso cycle."""
    from edge_node.pose.mle_kernel import elimination_structure

    S = elimination_structure(mle.BONES, 17)
    pos = S["pos_of"]
    blocks = {(int(S["ent_row"][e]), c) for c in range(17) for e in range(S["col_ptr"][c], S["col_ptr"][c + 1])}
    bones = {(max(pos[a], pos[b]), min(pos[a], pos[b])) for a, b in mle.BONES}
    assert bones <= blocks
    fill = {(S["joint_at"][r], S["joint_at"][c]) for r, c in blocks - bones}
    torso = {5, 6, 11, 12}
    assert all(set(f) <= torso for f in fill) and len(fill) <= 1
    # components: face 0-4 and body 5-16, contiguous in the order
    assert list(S["comp_ptr"]) == [0, 5, 17]
    assert set(S["joint_at"][:5]) == set(range(5))


def test_lidar_sets_of_several_nodes_sum_like_their_merged_gaussian():
    """refine_poses with several LiDAR sets per person (lidar_person) minimises the same function
    (up to a constant) as with their exact merge (`combine_gaussians`)."""
    from tests.reference.fusion_kernel_spec import combine_gaussians

    rng = np.random.default_rng(9)
    _, args = _instance(rng, n_views=2)
    truth = args["init"][0]
    means, covs = [], []
    for _ in range(2):
        A = rng.normal(size=(17, 3, 3)) * 0.1
        covs.append(A @ np.swapaxes(A, -1, -2) + 0.01 * np.eye(3))
        means.append(truth + rng.normal(0, 0.05, truth.shape))
    valid = np.zeros((2, 17), bool)
    valid[0, [5, 6, 11]] = True
    valid[1, [5, 11, 12]] = True
    sets = dict(args, lidar_mean=np.stack(means), lidar_cov=np.stack(covs), lidar_valid=valid,
                lidar_person=np.zeros(2, np.int64))
    mu, C, v = combine_gaussians(np.stack(means), np.stack(covs), valid)
    merged = dict(args, lidar_mean=mu[None], lidar_cov=C[None], lidar_valid=v[None])
    a, b = mle.refine_poses(**sets), mle.refine_poses(**merged)
    np.testing.assert_allclose(a.joints, b.joints, atol=1e-5)
    assert not np.allclose(a.joints, mle.refine_poses(**args).joints, atol=1e-3)  # the LiDAR terms count


def test_projected_covariance_equals_the_projection_of_the_full_one():
    """refine_poses(cov_map=G) returns G Cov G^T (P, r, r) of the full Laplace covariance Cov, in the
    compiled kernel (r block solves), guarded Hessians included (the numpy specification:
    tests/test_kernel_specs.py)."""
    rng = np.random.default_rng(13)
    guarded = 0
    for args, G in _projection_cases(rng):
        full = mle.refine_poses(**args)
        proj = mle.refine_poses(**args, cov_map=G)
        want = G @ full.covariance @ np.swapaxes(G, 1, 2)
        assert proj.covariance.shape == want.shape
        np.testing.assert_array_equal(proj.joints, full.joints)
        np.testing.assert_allclose(proj.covariance, want, rtol=0, atol=1e-10 * np.abs(want).max())
        np.testing.assert_array_equal(proj.covariance, np.swapaxes(proj.covariance, 1, 2))
        p = args["n_persons"]
        q = mle.quadratic_data(args["view_mean"], args["view_cov"], args["view_valid"], args["view_person"], p,
                               None, None, None)
        H = mle._Problem(q, args["bone_lengths"], args["bone_sigma"], args["init"], 0.5).derivatives(
            full.joints.reshape(p, -1), True)[2]
        guarded += int((np.linalg.eigvalsh(H[:, :15, :15])[:, 0] <= 0).sum()
                       + (np.linalg.eigvalsh(H[:, 15:, 15:])[:, 0] <= 0).sum())
    assert guarded  # the guarded-Hessian fallback was exercised
    # the yaw's map, as the central layer uses it
    args, _ = _projection_cases(rng)[0]
    L = yaw_map(np.ones((args["n_persons"], 17), bool))
    full = mle.refine_poses(**args)
    np.testing.assert_allclose(mle.refine_poses(**args, cov_map=L).covariance,
                               mle.project_covariance(L, full.covariance), rtol=1e-10)
    with pytest.raises(ValueError, match="cov_map"):
        mle.refine_poses(**args, cov_map=np.zeros((args["n_persons"], 2, 50)))
    with pytest.raises(ValueError, match="full covariance"):
        mle.refine_poses(**args, cov_map=L).joint_cov()
    none = dict(args, view_mean=args["view_mean"][:0], view_cov=args["view_cov"][:0], view_valid=args["view_valid"][:0],
                view_person=args["view_person"][:0], n_persons=0, init=args["init"][:0])
    assert mle.refine_poses(**none, cov_map=np.zeros((0, 2, 51))).covariance.shape == (0, 2, 2)


def test_torso_yaw_from_a_projected_covariance_equals_the_full_one():
    """torso_yaw(torso_cov=L Cov L^T) == torso_yaw(covariance=Cov), L = yaw_map(valid)."""
    rng = np.random.default_rng(14)
    args, _ = _projection_cases(rng)[2]
    res = mle.refine_poses(**args)
    p = args["n_persons"]
    for valid in (np.ones((p, 17), bool), rng.random((p, 17)) < 0.7):
        y, v = torso_yaw(res.joints, valid, res.covariance)
        proj = mle.refine_poses(**args, cov_map=yaw_map(valid))
        y2, v2 = torso_yaw(proj.joints, valid, torso_cov=proj.covariance)
        np.testing.assert_array_equal(y2, y)
        np.testing.assert_allclose(v2, v, rtol=1e-10)
    with pytest.raises(ValueError, match="not both"):
        torso_yaw(res.joints, valid, res.covariance, torso_cov=proj.covariance)
    with pytest.raises(ValueError, match="torso_cov"):
        torso_yaw(res.joints, valid, torso_cov=np.zeros((p, 3, 3)))


def test_refine_poses_checked_equals_refine_poses():
    """The unchecked entry (for the central layer's already validated arrays) gives the public
    function's result exactly, with and without LiDAR sets and a cov_map."""
    rng = np.random.default_rng(15)
    for args, G in _projection_cases(rng)[:3]:
        for kw in ({}, dict(cov_map=G)):
            want, got = mle.refine_poses(**args, **kw), mle.refine_poses_checked(**args, **kw)
            for name in ("joints", "valid", "cost", "iterations", "converged", "covariance"):
                np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    _, args = _instance(rng, n_views=2, lidar=True)
    want, got = mle.refine_poses(**args), mle.refine_poses_checked(**args)
    np.testing.assert_array_equal(got.joints, want.joints)
    np.testing.assert_array_equal(got.covariance, want.covariance)
