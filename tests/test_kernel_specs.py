"""Every compiled (numba) kernel equals its numpy specification (tests/reference/*_spec.py).

One table, `PAIRS`: per kernel, the function that runs the compiled kernel on a case, the one that
runs its spec on the same case, the check of the two results, and the cases (ids and builders:
random instances plus the edge cases each kernel special-cases). One test function runs every
(pair, case); `test_every_check_rejects_a_perturbed_result` shows each check can fail.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from central_layer import ekf, fusion_kernel, imm, tracking_kernel
from central_layer.association import cluster_rows, gated_costs
from central_layer.planning import qp_kernel, safety_kernel
from central_layer.planning.mpc import HUMAN_ACTIVE_RANGE_M, INF
from central_layer.planning.prediction import predict_cvtr
from central_layer.planning.ps_field import PersonalSpaceField, SymmetricField
from central_layer.planning.safety import BrakingSafetyFilter
from edge_node.backproject import backproject_gaussians
from edge_node.camera import CameraGeometry
from edge_node.lidar.cluster import _components
from edge_node.pose import mle, mle_kernel
from edge_node.pose.anthropometry import BONE_RATIO, bone_lengths_from_stature, bone_sigma
from edge_node.pose.yaw import ALL_VALID_MAP
from schemas import kinematics as kin
from schemas.config.planning import RobotConfig
from schemas.config.safety import SafetyConfig
from schemas.config.sensors import CameraConfig
from schemas.geometry import footprint_border_points
from schemas.skeleton import L_HIP, R_HIP
from tests.fusion_cases import cluster_across_nodes, covs, crowded_scene, scene
from tests.pose_cases import instance, projection_cases
from tests.reference import (
    backproject_spec,
    cluster_spec,
    fusion_kernel_spec,
    mle_kernel_spec,
    qp_kernel_spec,
    safety_kernel_spec,
    start_kernel_spec,
)
from tests.reference import tracking_kernel_spec as tracking_spec
from tests.safety_cases import safety_instance


@dataclass(frozen=True)
class Pair:
    """A compiled kernel and its spec: run(case) and spec(case) give the two results,
    check(got, want, case) raises AssertionError where they differ; cases ((id, builder), ...)."""

    kernel: str
    run: Callable[[Any], Any]
    spec: Callable[[Any], Any]
    check: Callable[[Any, Any, Any], None]
    cases: tuple[tuple[str, Callable[[], Any]], ...]


def _stream(seed: int, n: int, draw: Callable) -> Callable[[int], Any]:
    """Case k of n cases drawn one after the other from one generator (so a former loop's cases
    stay the same inputs): a cached list, built on first use."""
    build = functools.cache(lambda: (lambda rng: [draw(rng, k) for k in range(n)])(np.random.default_rng(seed)))
    return lambda k: build()[k]


# ---------------------------------------------------------------- edge_node.pose.mle_kernel.newton_batch
_SOLVER = _stream(11, 12, lambda rng, k: (instance(rng, n_views=1 + k % 3, drop=0.1 + 0.2 * (k % 3),
                                                   lidar=k % 2 == 0)[1], None))
_PROJECTED = functools.cache(lambda: projection_cases(np.random.default_rng(13)))


def _check_newton(got, want, case):
    np.testing.assert_array_equal(got.iterations, want.iterations)
    np.testing.assert_array_equal(got.converged, want.converged)
    np.testing.assert_allclose(got.joints, want.joints, atol=1e-9)
    np.testing.assert_allclose(got.cost, want.cost, rtol=1e-12)
    np.testing.assert_allclose(got.covariance, want.covariance, atol=1e-9 * np.abs(want.covariance).max())


NEWTON = Pair(
    "edge_node.pose.mle_kernel.newton_batch",
    lambda c: mle.refine_poses(**c[0], cov_map=c[1]),
    lambda c: mle_kernel_spec.refine_poses(**c[0], cov_map=c[1]),
    _check_newton,
    tuple((f"views-lidar-drops-{k}", functools.partial(_SOLVER, k)) for k in range(12))
    # 1-3 people, cov_map G; odd cases: a compressed start stopped after one step (max_iter=1)
    # whose exact Hessian is not positive definite (the guarded one is taken)
    + tuple((f"projected-{k}", functools.partial(lambda k: _PROJECTED()[k], k)) for k in range(10)),
)


# ---------------------------------------------------------------- mle_kernel.person_centers_batch
def _centres_case(seed: int, fallback: bool):
    """Persons 0, 1 fully observed; with fallback, person 2 has no torso or leg joint (falls back to
    the others) and person 3 nothing observed (centre 0)."""
    rng = np.random.default_rng(seed)
    _, a1 = instance(rng, n_views=2, drop=0.3)
    _, a2 = instance(rng, n_views=1, drop=0.0, lidar=not fallback)
    vm = np.concatenate([a1["view_mean"]] + [a2["view_mean"]] * 3)  # views 0, 1: person 0; 2, 3, 4: persons 1-3
    vc = np.concatenate([a1["view_cov"]] + [a2["view_cov"]] * 3)
    vv = np.concatenate([a1["view_valid"]] + [a2["view_valid"]] * 3)
    if fallback:
        vv[3, mle._CENTER_JOINTS] = False
        vv[4] = False
    return mle.quadratic_data(vm, vc, vv, np.array([0, 0, 1, 2, 3]), 4, None, None, None)


def _check_centres(got, want, case):
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert np.all(np.isfinite(got))


CENTRES = Pair(
    "edge_node.pose.mle_kernel.person_centers_batch",
    mle.person_centers,
    mle_kernel_spec.person_centers,
    _check_centres,
    (("fallback-and-unobserved", functools.partial(_centres_case, 12, True)),
     ("all-observed", functools.partial(_centres_case, 14, False))),
)


# ---------------------------------------------------------------- mle_kernel's data terms and start helpers
def _data_case(kind: str):
    """Kernel arguments of `mle_kernel.quadratic_sums` (C-contiguous, the kernel's dtypes) and the
    start init (P, 17, 3): one or two people from the solver's instances; 'degenerate': valid joints
    with a singular, a negative definite and a huge covariance (all ignored or kept as the kernel
    does); 'lidar-sets': two LiDAR sets for person 0, none for person 1 (who has no view either)."""
    a = _SOLVER(0 if kind != "views-only" else 1)[0]
    vm, vc, vv = (np.array(a[k]) for k in ("view_mean", "view_cov", "view_valid"))
    vp = np.zeros(vm.shape[0], np.int64)
    lm, lc, lv, lp = mle._NO_LIDAR
    init = np.array(a["init"])
    if a["lidar_mean"] is not None and kind != "views-only":
        lm, lc, lv, lp = (np.array(a["lidar_mean"]), np.array(a["lidar_cov"]), np.array(a["lidar_valid"]),
                          np.zeros(1, np.int64))
    if kind == "degenerate":
        vv[0, :4] = True
        vc[0, 0] = 0.0
        vc[0, 1] = -np.eye(3)
        vc[0, 2] = 1e200 * np.eye(3)
        vc[0, 3] = np.diag([1.0, 1.0, 0.0])
    if kind == "lidar-sets":
        lm, lc, lv = np.concatenate([lm, lm + 0.05]), np.concatenate([lc, 2.0 * lc]), np.concatenate([lv, ~lv])
        lp = np.zeros(2, np.int64)
        init = np.concatenate([init, init + 1.0])
    p = init.shape[0]
    c = np.ascontiguousarray
    args = (c(vm), c(vc), c(vv), vp, p, c(lm), c(lc), c(lv), lp)
    return args, init


def _check_data(got, want, case):
    A, b, cc, obs = got
    np.testing.assert_array_equal(obs, want[3])
    np.testing.assert_allclose(A, want[0], rtol=1e-10, atol=1e-10 * np.abs(want[0]).max())
    np.testing.assert_allclose(b, want[1], rtol=1e-10, atol=1e-10 * np.abs(want[1]).max())
    np.testing.assert_allclose(cc, want[2], rtol=1e-10)


_DATA_KINDS = ("views-lidar", "views-only", "degenerate", "lidar-sets")
QUADRATIC = Pair(
    "edge_node.pose.mle_kernel.quadratic_sums",
    lambda c: mle_kernel.quadratic_sums(*c[0]),
    lambda c: mle_kernel_spec.quadratic_sums(*c[0]),
    _check_data,
    tuple((kind, functools.partial(_data_case, kind)) for kind in _DATA_KINDS),
)


def _centred_case(kind: str):
    args, init = _data_case(kind)
    A, b, c, observed = mle_kernel.quadratic_sums(*args)
    return A, b, c, observed, init, 1.0 / 0.5**2


def _check_centred(got, want, case):
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_allclose(got[1], want[1], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got[2], want[2], rtol=0, atol=1e-9 * max(1.0, np.abs(case[2]).max()))


CENTRED = Pair(
    "edge_node.pose.mle_kernel.centred_form",
    lambda c: mle_kernel.centred_form(*c),
    lambda c: mle_kernel_spec.centred_form(*c),
    _check_centred,
    tuple((kind, functools.partial(_centred_case, kind)) for kind in _DATA_KINDS),
)


def _matrices(kind: str):
    rng = np.random.default_rng(21)
    if kind == "random":
        M = rng.normal(size=(40, 3, 3))
        return M
    if kind == "near-singular":
        M = rng.normal(size=(10, 3, 3))
        M[:, 2] = M[:, 0] + 1e-9 * rng.normal(size=(10, 3))
        return M
    # exactly singular: zeros, rank 1, a zero row (inf / NaN, no exception)
    u = rng.normal(size=3)
    return np.array([np.zeros((3, 3)), np.outer(u, u), np.diag([1.0, 2.0, 0.0])])


def _check_inv3(got, want, case):
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0, equal_nan=True)


INV3 = Pair(
    "edge_node.pose.mle_kernel.inv3_batch",
    lambda m: mle_kernel.inv3_batch(np.ascontiguousarray(m)),
    mle_kernel_spec.inv3_batch,
    _check_inv3,
    tuple((kind, functools.partial(_matrices, kind)) for kind in ("random", "near-singular", "singular")),
)


def _covariances(kind: str):
    if kind == "back-projected":
        return np.ascontiguousarray(np.array(_SOLVER(2)[0]["view_cov"]).reshape(-1, 3, 3))
    # zero (the 1e-300 floor), isotropic (stays -e_z), dominant axis pointing up (flipped down)
    up = np.diag([0.01, 0.01, 1.0]) + 0.3 * np.outer([1.0, 0.0, 1.0], [1.0, 0.0, 1.0])
    return np.array([np.zeros((3, 3)), np.eye(3), up, -up])


RAY_AXIS = Pair(
    "edge_node.pose.mle_kernel.ray_axis_batch",
    mle_kernel.ray_axis_batch,
    mle_kernel_spec.ray_axis_batch,
    lambda got, want, case: np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15),
    tuple((kind, functools.partial(_covariances, kind)) for kind in ("back-projected", "edge-cases")),
)


_S = mle._S
_S_FACTOR = [_S[k] for k in ("joint_at", "col_ptr", "ent_row", "upd_ptr", "upd_a", "upd_b", "upd_t", "bone_ent")]


def _person_problem(k: int, compressed: bool):
    """One person's eq.-7 problem (the solver's instance k) and a point x (51,) near its start, or
    with compressed True a start shrunk to 0.3 of its size (compressed bones: r < 0)."""
    a = _SOLVER(k)[0]
    q = mle.quadratic_data(a["view_mean"], a["view_cov"], a["view_valid"], a["view_person"], 1, a["lidar_mean"],
                           a["lidar_cov"], a["lidar_valid"])
    prob = mle._Problem(q, a["bone_lengths"], a["bone_sigma"], a["init"], 0.5)
    rng = np.random.default_rng(50 + k)
    x = a["init"][0]
    if compressed:
        x = x.mean(axis=0) + 0.3 * (x - x.mean(axis=0))
    return prob, (x + rng.normal(0, 0.03, x.shape)).reshape(-1)


def _dense_hessian(D, M):
    """H (51, 51) of the kernel's blocks: D_j on the diagonal, -M_b on the bone blocks (a, b), (b, a)."""
    H = np.zeros((17, 3, 17, 3))
    for j in range(17):
        H[j, :, j, :] = D[j]
    for b, (i, j) in enumerate(mle.BONES):
        H[i, :, j, :] = H[j, :, i, :] = -M[b]
    return H.reshape(51, 51)


def _derivatives_kernel(case):
    prob, x, exact = case
    D, M, g = np.empty((17, 3, 3)), np.empty((len(mle.BONES), 3, 3)), np.empty((17, 3))
    cost = mle_kernel.derivatives(x.reshape(17, 3), np.ascontiguousarray(2 * prob.A[0]), prob.m[0].reshape(17, 3),
                                  float(prob.k[0]), prob.l[0].copy(), prob.w2[0].copy(), mle._IA64, mle._IB64, exact,
                                  D, M, g)
    return cost, g.reshape(-1), _dense_hessian(D, M)


def _check_derivatives(got, want, case):
    np.testing.assert_allclose(got[0], want[0], rtol=1e-12)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-10, atol=1e-10 * np.abs(want[1]).max())
    np.testing.assert_allclose(got[2], want[2], rtol=1e-10, atol=1e-10 * np.abs(want[2]).max())


DERIVATIVES = Pair(
    "edge_node.pose.mle_kernel.derivatives",
    _derivatives_kernel,
    lambda c: mle_kernel_spec.derivatives(*c),
    _check_derivatives,
    tuple((f"inst{k}-{'compressed' if cp else 'start'}-{'exact' if ex else 'guarded'}",
           functools.partial(lambda k, cp, ex: (*_person_problem(k, cp), ex), k, cp, ex))
          for k in (0, 1, 2) for cp in (False, True) for ex in (True, False)),
)


def _solve_case(k: int, lam: float, sign: float):
    """The damped system (sign H + lam diag(sign H)) delta = b of instance k's guarded Hessian;
    sign -1: negated (not positive definite: the factorisation must report it)."""
    prob, x = _person_problem(k, False)
    case = _derivatives_kernel((prob, x, False))
    return sign * case[2], lam, np.random.default_rng(60 + k).normal(size=51)


def _blocks(H):
    """The kernel's blocks (D (17, 3, 3), M (B, 3, 3)) of a dense eq.-7 Hessian H (51, 51)."""
    H4 = H.reshape(17, 3, 17, 3)
    D = np.ascontiguousarray(np.stack([H4[j, :, j, :] for j in range(17)]))
    M = np.ascontiguousarray(np.stack([-H4[i, :, j, :] for i, j in mle.BONES]))
    return D, M


def _factor_solve_kernel(case):
    H, lam, b = case
    D, M = _blocks(H)
    Ld, Lo = np.empty((17, 3, 3)), np.empty((len(_S["ent_row"]), 3, 3))
    if not mle_kernel.factor(D, M, 1.0, lam, 0.0, 0, 17, *_S_FACTOR, Ld, Lo):
        return False, None
    y = np.ascontiguousarray(b.reshape(17, 3)[_S["joint_at"]])
    mle_kernel.solve(Ld, Lo, 0, 17, _S["col_ptr"], _S["ent_row"], y)
    xs = np.empty((17, 3))
    xs[_S["joint_at"]] = y
    return True, xs.reshape(-1)


def _check_factor_solve(got, want, case):
    assert got[0] == want[0]
    if want[0]:
        np.testing.assert_allclose(got[1], want[1], rtol=1e-8, atol=1e-10)


FACTOR_SOLVE = Pair(
    "edge_node.pose.mle_kernel.factor",
    _factor_solve_kernel,
    lambda c: mle_kernel_spec.damped_solve(*c),
    _check_factor_solve,
    tuple((f"inst{k}-lam{lam}", functools.partial(_solve_case, k, lam, 1.0)) for k in (0, 1, 2) for lam in (0.0, 0.3))
    + (("not-positive-definite", functools.partial(_solve_case, 0, 0.0, -1.0)),),
)


# ---------------------------------------------------------------- edge_node.pose.start_kernel.best_candidates
_STARTS = _stream(8, 6, lambda rng, k: instance(rng, n_views=1 + k % 2, drop=0.2, lidar=k % 2 == 0)[1])
_START_KEYS = ("view_mean", "view_cov", "view_valid", "view_person", "n_persons", "lidar_mean", "lidar_cov",
               "lidar_valid")


def _start_arguments(case):
    """(start, the arguments `initial_pose` passed to the compiled candidate search)."""
    k, stature, n_yaw = case
    kw = {a: _STARTS(k)[a] for a in _START_KEYS}
    seen, real = [], mle._best_candidate_compiled

    def recording(*args):
        seen.append(args)
        return real(*args)

    mle._best_candidate_compiled = recording
    try:
        out = mle.initial_pose(**kw, stature=stature, n_yaw=n_yaw)
    finally:
        mle._best_candidate_compiled = real
    return out, seen[0]


START = Pair(
    "edge_node.pose.start_kernel.best_candidates",
    lambda c: _start_arguments(c)[0],
    lambda c: start_kernel_spec.best_candidates(*_start_arguments(c)[1]),
    lambda got, want, case: np.testing.assert_allclose(got, want, atol=1e-12),
    tuple((f"inst{k}-stature-{'est' if st is None else 'given'}", functools.partial(lambda c: c, (k, st, 8)))
          for k in range(6) for st in (None, np.array([1.75])))
    + (("three-yaws", functools.partial(lambda c: c, (0, None, 3))),),
)


# ---------------------------------------------------------------- edge_node.backproject._backproject_gaussians
def _camera(pitch_deg: float) -> CameraGeometry:
    return CameraGeometry(CameraConfig(id="isn1/left", resolution=(1280, 720), fx=537.0, fy=536.0, cx=641.0,
                                       cy=359.0, position=(3.0, 0.5, 3.0), yaw_deg=20.0, pitch_deg=pitch_deg))


def _pixels_case(pitch_deg: float, shape: tuple, seed: int, sigma_zero: bool = False):
    rng = np.random.default_rng(seed)
    px = np.stack([rng.uniform(0, 1280, shape), rng.uniform(0, 720, shape)], -1)
    z = rng.uniform(0.0, 1.8, shape)
    s = np.zeros(shape[:1] + (1,) * (len(shape) - 1)) if sigma_zero else rng.uniform(2.0, 6.0, shape[:1] + (1,))
    return px, z, s, rng.uniform(0.02, 0.1, shape), _camera(pitch_deg).H


def _check_backprojection(got, want, case):
    np.testing.assert_array_equal(got[2], want[2])
    np.testing.assert_allclose(got[0], want[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-10, atol=1e-12)


def _horizon_case():
    """A nearly level camera: rays of the top rows go up and never reach the floor (not ok)."""
    px = np.array([[640.0, 5.0], [640.0, 700.0], [20.0, 40.0]])
    return px, np.zeros(3), np.full(3, 3.0), np.full(3, 0.05), _camera(5.0).H


BACKPROJECT = Pair(
    "edge_node.backproject._backproject_gaussians",
    lambda c: backproject_gaussians(*c),
    lambda c: backproject_spec.backproject_gaussians(*c),
    _check_backprojection,
    (("behind-camera-mixed", functools.partial(_pixels_case, 20.0, (6, 17), 3)),
     ("all-in-front", functools.partial(_pixels_case, 40.0, (4, 17), 4)),
     ("zero-pixel-sigma", functools.partial(_pixels_case, 40.0, (2, 17), 5, True)),
     ("rays-above-the-horizon", _horizon_case)),
)


# ---------------------------------------------------------------- edge_node.lidar.cluster._grid_components
def _lidar_draw(rng, trial):
    n = int(rng.integers(2, 300))
    centres = rng.uniform(0, 8, (4, 2))  # blobs plus scattered points
    xy = np.concatenate([centres[rng.integers(4, size=n // 2)] + rng.normal(0, 0.1, (n // 2, 2)),
                         rng.uniform(0, 8, (n - n // 2, 2))])
    step = [0.002, 0.007, 0.03][trial % 3]  # the last makes the range term dominate far away
    return xy, step


_LIDAR = _stream(4, 12, _lidar_draw)
_ORIGIN = np.array([0.0, 0.0, 3.0])


def _lidar_edge(kind: str):
    if kind == "two-coincident":
        return np.array([[2.0, 1.0], [2.0, 1.0]]), 0.007
    if kind == "all-isolated":
        return np.column_stack([np.arange(6) * 1.5, np.zeros(6)]), 0.002
    # a chain 0.2 m apart: one component through links each within the 0.22 m base spacing
    return np.column_stack([1.0 + 0.2 * np.arange(8), np.full(8, 0.5)]), 0.002


CLUSTER = Pair(
    "edge_node.lidar.cluster._grid_components",
    lambda c: _components(c[0], _ORIGIN, c[1], 0.22, 2.5),
    lambda c: cluster_spec.single_linkage_labels(c[0], _ORIGIN, c[1], 0.22, 2.5),
    lambda got, want, case: np.testing.assert_array_equal(got, want),
    tuple((f"blobs-{k}", functools.partial(_LIDAR, k)) for k in range(12))
    + tuple((kind, functools.partial(_lidar_edge, kind)) for kind in ("two-coincident", "all-isolated", "chain")),
)


# ---------------------------------------------------------------- central_layer.tracking_kernel
_PEOPLE_NOISES = [
    ekf.ProcessNoise(0.15, 0.2, 0.02),
    ekf.ProcessNoise(1.5, 2.0, 0.3),
    ekf.ProcessNoise(0.15, 0.2, 0.02, speed_tau_s=0.2),  # the stopping model
]
_PEOPLE_RATES = np.array([[-0.35, 0.3, 0.05], [1.0, -1.05, 0.05], [0.5, 0.5, -1.0]])
_ROBOT_NOISES = [ekf.ProcessNoise(0.3, 0.3, 0.05), ekf.ProcessNoise(1.2, 1.2, 0.2)]
_ROBOT_RATES = np.array([[-0.3, 0.3], [1.0, -1.0]])
_MODEL_SETS = {"people": (_PEOPLE_NOISES, _PEOPLE_RATES), "robot": (_ROBOT_NOISES, _ROBOT_RATES)}
_TOL = 1e-9


def _random_batch(rng, K, M, dt):
    """K tracks x M models with the hard cases in it: omega = 0, 1e-9 and just either side of the
    small-turn threshold, headings spread across the +-pi wrap, fast turns, standing people."""
    xs = np.column_stack([
        rng.normal(0, 3, (K * M, 2)), rng.uniform(-np.pi, np.pi, K * M), rng.uniform(-1.8, 1.8, K * M),
        rng.normal(0, 0.6, K * M),
    ]).reshape(K, M, 5)
    T = max(abs(dt), 1e-3)
    small = ekf._SMALL_TURN / T
    xs[0, :, 4] = 0.0
    xs[1, :, 4] = 1e-9
    xs[2, :, 4] = small * (1 - 1e-6) * np.array([1, -1, 1][:M])
    xs[3, :, 4] = small * (1 + 1e-6) * np.array([-1, 1, 1][:M])
    xs[4, :, 2] = np.array([np.pi - 0.01, -np.pi + 0.01, np.pi][:M])  # models on both sides of the wrap
    xs[5, :, 2] = np.array([np.pi, -np.pi + 1e-12, np.pi - 1e-12][:M])
    xs[6, :, 3] = 0.0  # standing
    xs[7, :, 4] = 2.5  # fast turn
    A = rng.normal(size=(K, M, 5, 5)) * 0.15
    Ps = A @ np.swapaxes(A, -1, -2) + 0.01 * np.eye(5)
    mu = rng.dirichlet(np.ones(M), K)
    mu[8] = 1.0 / M  # a newborn's uniform probabilities
    mu[9] = np.array([1 - 1e-4 * (M - 1)] + [1e-4] * (M - 1))  # one model dominant at the floor
    return xs, Ps, mu


def _assert_states_close(a, b, tol=_TOL):
    """States (..., 5): yaw compared as a wrapped difference; all entries to tol relative to their scale."""
    d = a - b
    d[..., 2] = ekf.wrap_angle(d[..., 2])
    scale = np.maximum(1.0, np.abs(b))
    assert np.all(np.abs(d) <= tol * scale), float(np.max(np.abs(d) / scale))


def _assert_close(a, b, tol=_TOL):
    scale = np.maximum(1.0, np.abs(b).max())
    assert np.max(np.abs(a - b)) <= tol * scale, float(np.max(np.abs(a - b)) / scale)


def _transition_kernel(rates):
    out = []
    for dt in (0.0, 0.01, -0.1, 0.37, 3.0, 40.0):
        Pi = np.empty_like(rates)
        tracking_kernel.transition_matrix(rates, dt, imm._EXPM_ORDER, Pi)
        out.append(Pi)
    return np.array(out)


def _check_transition(got, want, case):
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.sum(axis=-1), 1.0)


TRANSITION = Pair(
    "central_layer.tracking_kernel.transition_matrix",
    _transition_kernel,
    lambda rates: np.array([tracking_spec.transition_matrix(rates, dt) for dt in (0.0, 0.01, -0.1, 0.37, 3.0, 40.0)]),
    _check_transition,
    (("people-3-models", lambda: _PEOPLE_RATES), ("robot-2-models", lambda: _ROBOT_RATES),
     ("no-switching", lambda: np.zeros((2, 2))), ("fast-switching", lambda: np.array([[-5.0, 5.0], [2.0, -2.0]]))),
)


def _angles():
    return np.concatenate([[np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 7.0, -7.0, 1e3, -1e3, np.pi + 1e-12],
                           np.random.default_rng(0).uniform(-20, 20, 200)])


def _check_wrap(got, want, case):
    assert np.all(got > -np.pi) and np.all(got <= np.pi)
    np.testing.assert_array_equal(got, want)


WRAP = Pair(
    "central_layer.tracking_kernel.wrap_angle",
    lambda a: np.array([tracking_kernel.wrap_angle(float(v)) for v in a]),
    tracking_spec.wrap_angle,
    _check_wrap,
    (("pi-multiples-and-random", _angles),),
)


def _predict_case(model_set: str, dt: float):
    noises, rates = _MODEL_SETS[model_set]
    rng = np.random.default_rng(int(1000 * abs(dt)) + len(noises))
    return (*_random_batch(rng, 12, len(noises), dt), dt, model_set)


def _predict_kernel(case):
    xs, Ps, mu, dt, model_set = case
    return imm.predict_combined(xs, Ps, mu, dt, imm.ModelSet.of(*_MODEL_SETS[model_set]))


def _predict_spec(case):
    xs, Ps, mu, dt, model_set = case
    x1, P1, c1 = tracking_spec.predict_batch(xs, Ps, mu, dt, *_MODEL_SETS[model_set])
    return (x1, P1, c1, *tracking_spec.combine_batch(x1, P1, c1))


def _check_predict(got, want, case):
    x1, P1, c1, X, PP = got
    _assert_states_close(x1, want[0])
    _assert_close(P1, want[1])
    _assert_close(c1, want[2])
    _assert_states_close(X, want[3])
    _assert_close(PP, want[4])
    assert np.all((X[:, 2] > -np.pi) & (X[:, 2] <= np.pi)) and np.all((x1[..., 2] > -np.pi) & (x1[..., 2] <= np.pi))
    xs, Ps, mu, dt, model_set = case
    if model_set == "people" and dt > 0:
        # the stopping model really decays the speed of its (mixed) state: v' = v e^{-dt/tau}
        assert np.any(np.abs(x1[:, 2, 3]) < np.abs(x1[:, 0, 3]) - 1e-6)
    # the wrapper of the general API agrees too
    xb, Pb, cb = imm.predict_batch(xs, Ps, mu, dt, *_MODEL_SETS[model_set])
    assert np.array_equal(xb, x1) and np.array_equal(Pb, P1) and np.array_equal(cb, c1)


PREDICT = Pair(
    "central_layer.tracking_kernel.imm_predict",
    _predict_kernel,
    _predict_spec,
    _check_predict,
    tuple((f"{m}-dt{dt}", functools.partial(_predict_case, m, dt)) for m in ("people", "robot")
          for dt in (0.1, 0.033, -0.07, 0.0, 0.6, 4.0)),
)


def _measurements(rng, xs, no_yaw):
    """[x, y, yaw] measurements near model 0 of each track (yaw innovations across the wrap),
    per model (K, M, 3); rows no_yaw: position only (each model's own yaw, R_yaw = 1e8)."""
    K, M = xs.shape[:2]
    z = np.column_stack([xs[:, 0, :2] + rng.normal(0, 0.15, (K, 2)),
                         ekf.wrap_angle(xs[:, 0, 2] + rng.normal(0, 0.4, K))])
    z[4, 2] = -xs[4, 0, 2]  # near +-pi on the other side of the wrap
    zj = np.repeat(z[:, None, :], M, axis=1)
    zj[no_yaw, :, 2] = xs[no_yaw, :, 2]
    L = rng.normal(size=(K, 2, 2)) * 0.05
    R = np.zeros((K, 3, 3))
    R[:, :2, :2] = L @ np.swapaxes(L, -1, -2) + 0.03**2 * np.eye(2)
    R[:, 2, 2] = np.where(no_yaw, 1.0e8, rng.uniform(0.08, 1.0, K) ** 2)
    return z, zj, R


def _update_case(model_set: str, seed: int):
    """Predicted tracks (by the spec), measurements with position-only rows (one across the wrap)."""
    noises, rates = _MODEL_SETS[model_set]
    M = len(noises)
    rng = np.random.default_rng(10 + seed)
    xs0, Ps0, mu0 = _random_batch(rng, 12, M, 0.1)
    xs, Ps, c = tracking_spec.predict_batch(xs0, Ps0, mu0, 0.1, noises, rates)
    no_yaw = rng.random(12) < 0.4
    no_yaw[5] = True
    z, zj, R = _measurements(rng, xs, no_yaw)
    return dict(xs=xs, Ps=Ps, c=c, z=z, zj=zj, R=R, no_yaw=no_yaw, rng=rng)


def _update_spec(case):
    xs, Ps, c, zj, R = (case[k] for k in ("xs", "Ps", "c", "zj", "R"))
    K, M = c.shape
    x1, P1, mu1 = tracking_spec.update_batch(xs, Ps, c, zj, R)
    nis = tracking_spec.ekf_update_batch(xs.reshape(-1, 5), Ps.reshape(-1, 5, 5), zj.reshape(-1, 3),
                           np.repeat(R, M, axis=0))[4].reshape(K, M)
    return (x1, P1, mu1, *tracking_spec.combine_batch(x1, P1, mu1), nis)


def _check_update(got, want, case):
    x1, P1, mu1, X, PP, nis = got
    _assert_states_close(x1, want[0])
    _assert_close(P1, want[1])
    _assert_close(mu1, want[2])
    _assert_close(nis, want[5])
    _assert_states_close(X, want[3])
    _assert_close(PP, want[4])
    xs, Ps, c, z, R, no_yaw = (case[k] for k in ("xs", "Ps", "c", "z", "R", "no_yaw"))
    M = c.shape[1]
    assert np.all(mu1 >= imm._MU_FLOOR / (1 + M * imm._MU_FLOOR) - 1e-15) and np.allclose(mu1.sum(axis=1), 1.0)
    # position-only rows are (up to the 1e-8 information of R_yaw = 1e8) the m = 2 update of [x, y]
    for k in np.flatnonzero(no_yaw):
        for j in range(M):
            r = tracking_spec.ekf_update(xs[k, j], Ps[k, j], z[k, :2], R[k, :2, :2])
            assert np.allclose(x1[k, j], r.x, atol=1e-6) and np.allclose(P1[k, j], r.P, atol=1e-6)
    # the tracker's form (`imm_update_detections`): the same measurements gathered from a detection set
    rng, D = np.random.default_rng(99), 15
    perm = rng.permutation(D)[:12]
    pos, pos_cov, yaw, yaw_var = rng.normal(size=(D, 2)), np.tile(np.eye(2), (D, 1, 1)), rng.normal(size=D), np.ones(D)
    pos[perm], pos_cov[perm], yaw[perm] = z[:, :2], R[:, :2, :2], z[:, 2]
    yaw_var[perm] = np.where(no_yaw, 1.0, R[:, 2, 2])
    out = imm.update_detections(xs, Ps, c, pos, pos_cov, yaw, yaw_var, perm, ~no_yaw, 1.0e8)
    for a, b in zip(out, got):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12)


UPDATE = Pair(
    "central_layer.tracking_kernel.imm_update",
    lambda c: imm.update_combined(c["xs"], c["Ps"], c["c"], c["zj"], c["R"]),
    _update_spec,
    _check_update,
    tuple((f"{m}-seed{s}", functools.partial(_update_case, m, s)) for m in ("people", "robot") for s in (0, 1, 2)),
)

_COMBINE = _stream(5, 2, lambda rng, k: _random_batch(rng, 12, 2 + k, 0.1))


def _check_combine(got, want, case):
    _assert_states_close(got[0], want[0])
    _assert_close(got[1], want[1])
    xs, Ps, mu = case
    for k in range(xs.shape[0]):  # and the single-track form
        x1, P1 = tracking_spec.combine(xs[k], Ps[k], mu[k])
        _assert_states_close(got[0][k], x1)
        _assert_close(got[1][k], P1)


COMBINE = Pair(
    "central_layer.tracking_kernel.imm_combine",
    lambda c: imm.combine_batch(*c),
    lambda c: tracking_spec.combine_batch(*c),
    _check_combine,
    (("2-models", functools.partial(_COMBINE, 0)), ("3-models", functools.partial(_COMBINE, 1))),
)


def _yaw_gate_case(seed: int, D: int):
    """K = 6 tracks, D pairs; pair 0: zero variances (0 / 0 or x / 0: beyond), some invalid yaws."""
    rng = np.random.default_rng(seed)
    K = 6
    x = rng.normal(size=(K, 5)) * 3.0
    P = np.zeros((K, 5, 5))
    P[:, 2, 2] = rng.uniform(0.01, 0.5, K)
    P[0, 2, 2] = 0.0
    yaw, yaw_var = rng.uniform(-np.pi, np.pi, D), rng.uniform(0.01, 0.3, D)
    yaw_var[0] = 0.0
    valid = rng.random(D) < 0.8
    valid[0] = True
    rows = np.sort(np.concatenate([[0, 0], rng.integers(0, K, D - 2)])).astype(np.int64)
    if D == 8:  # the former test's pairs
        rows = np.array([0, 0, 1, 2, 3, 4, 5, 5], np.int64)
    return x, P, rows, yaw, yaw_var, valid, np.arange(D, dtype=np.int64), 9.0


def _yaw_gate_kernel(case):
    n = case[2].shape[0]
    nu, state = np.empty(n), np.empty(n, np.int64)
    tracking_kernel.yaw_gate(*case, nu, state)
    return nu, state


def _check_yaw_gate(got, want, case):
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert (tracking_spec.YAW_NONE, tracking_spec.YAW_WITHIN, tracking_spec.YAW_BEYOND) == (
        tracking_kernel.YAW_NONE, tracking_kernel.YAW_WITHIN, tracking_kernel.YAW_BEYOND)
    assert got[1][0] == tracking_kernel.YAW_BEYOND


YAW_GATE = Pair(
    "central_layer.tracking_kernel.yaw_gate",
    _yaw_gate_kernel,
    lambda c: tracking_spec.yaw_gate(*c),
    _check_yaw_gate,
    (("8-pairs-zero-variance", functools.partial(_yaw_gate_case, 3, 8)),
     ("30-pairs", functools.partial(_yaw_gate_case, 4, 30))),
)


def _gated_case(seed: int):
    rng = np.random.default_rng(seed)
    N, M = rng.integers(1, 9, 2)
    pa, pb = rng.uniform(0, 2, (N, 2)), rng.uniform(0, 2, (M, 2))
    Ca, Cb = covs(rng, N), covs(rng, M)
    Ca[0] = 0.0  # a degenerate pair covariance only if both are zero: det floored at 1e-18
    Cb[0] = 0.0
    return pa, Ca, rng.integers(0, 2, N), pb, Cb, rng.integers(0, 2, M), 13.8, 0.8


def _check_gated(got, want, case):
    np.testing.assert_allclose(got[0], want[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(got[1], want[1])


GATED = Pair(
    "central_layer.fusion_kernel.gated_costs",
    lambda c: gated_costs(*c[:6], gate_chi2=c[6], gate_m=c[7]),
    lambda c: fusion_kernel_spec.gated_costs(*c),
    _check_gated,
    tuple((f"degenerate-pair-seed{s}", functools.partial(_gated_case, s)) for s in range(5)),
)


def _detections(seed: int, n: int, symmetric: bool):
    """Node detections pose (n, 3), pose_cov (n, 3, 3) (random: not symmetric unless asked) and the floors."""
    rng = np.random.default_rng(seed)
    pose, cov = rng.normal(size=(n, 3)), rng.normal(size=(n, 3, 3))
    if symmetric:
        cov = cov @ np.swapaxes(cov, 1, 2)
    return pose, cov, 0.04**2, 0.08**2


def _detection_rows_kernel(case):
    pose, pose_cov, fv, yfv = case
    n = pose.shape[0]
    pos, cov, yaw, yv = np.empty((n, 2)), np.empty((n, 2, 2)), np.empty(n), np.empty(n)
    fusion_kernel.detection_rows(pose, pose_cov, fv, yfv, pos, cov, yaw, yv)
    return pos, cov, yaw, yv


def _check_detection_rows(got, want, case):
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    np.testing.assert_allclose(got[1], fusion_kernel_spec.floor_cov(case[1][:, :2, :2], 0.04), rtol=0, atol=1e-15)


DETECTION_ROWS = Pair(
    "central_layer.fusion_kernel.detection_rows",
    _detection_rows_kernel,
    lambda c: fusion_kernel_spec.detection_rows(*c),
    _check_detection_rows,
    (("unsymmetric", functools.partial(_detections, 0, 7, False)),
     ("symmetric", functools.partial(_detections, 1, 12, True)),
     ("none", functools.partial(_detections, 2, 0, True))),
)


def _skeletons(has_cov: bool):
    """9 fused skeletons: a degenerate torso (F = 0, not usable), variances clipped at 1e-6 and at
    pi^2, a NaN joint, an inf covariance."""
    rng = np.random.default_rng(3)
    Q = 9
    joints = rng.normal(size=(Q, 17, 3))
    joints[1] = 0.0
    A = rng.normal(size=(Q, 2, 2)) * 0.1
    cov = A @ np.swapaxes(A, 1, 2)
    cov[2] *= 1e-12
    cov[3] *= 1e6
    joints[4, 7, 1] = np.nan
    cov[5, 0, 1] = np.inf
    return joints, has_cov, cov, np.array(ALL_VALID_MAP), L_HIP, R_HIP


def _skeleton_poses_kernel(case):
    Q = case[0].shape[0]
    out = np.empty(Q, bool), np.empty((Q, 2)), np.empty(Q), np.empty(Q)
    fusion_kernel.skeleton_poses(*case, *out)
    return out


def _check_skeleton_poses(got, want, case):
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[3], want[3], rtol=1e-10, atol=0)
    assert got[3][1] == np.pi**2 and got[2][1] == 0.0


SKELETON_POSES = Pair(
    "central_layer.fusion_kernel.skeleton_poses",
    _skeleton_poses_kernel,
    lambda c: fusion_kernel_spec.skeleton_poses(*c),
    _check_skeleton_poses,
    (("with-torso-cov", functools.partial(_skeletons, True)), ("without-cov", functools.partial(_skeletons, False))),
)


def _frames_layout(kind: str):
    if kind == "mixed":
        return np.array([2, 0, 3, 1]), np.array([1, 2, 0, 0]), np.array([True, False, True, True]), 0, 1
    if kind == "empty-frames":
        return np.array([0, 0, 2]), np.array([0, 0, 0]), np.array([False, True, True]), 0, 1
    return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, bool), 0, 1


def _frame_rows_kernel(case):
    n_p, n_r, hv, pc, rc = case
    n = int(n_p.sum() + n_r.sum())
    offs, node, person = np.empty(n_p.size + 1, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    cls, views = np.empty(n, np.int64), np.empty(n, bool)
    fusion_kernel.frame_rows(n_p.astype(np.int64), n_r.astype(np.int64), hv, pc, rc, offs, cls, node, person, views)
    return offs, cls, node, person, views


def _check_arrays_equal(got, want, case):
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


FRAME_ROWS = Pair(
    "central_layer.fusion_kernel.frame_rows",
    _frame_rows_kernel,
    lambda c: fusion_kernel_spec.frame_rows(*c),
    _check_arrays_equal,
    tuple((kind, functools.partial(_frames_layout, kind)) for kind in ("mixed", "empty-frames", "no-frames")),
)


def _admissible(seed: int, shared: str):
    """A random (N, M) set of disjoint admissible entries; shared 'row' / 'col': one row / column
    gets a second one (not disjoint)."""
    rng = np.random.default_rng(seed)
    N, M = (int(v) for v in rng.integers(2, 9, 2))
    adm = np.zeros((N, M), bool)
    perm_r, perm_c = rng.permutation(N), rng.permutation(M)
    k = int(rng.integers(1, min(N, M) + 1))
    adm[perm_r[:k], perm_c[:k]] = True
    if shared == "row":
        adm[perm_r[0], (perm_c[0] + 1) % M] = True
    elif shared == "col":
        adm[(perm_r[0] + 1) % N, perm_c[0]] = True
    return adm


def _disjoint_kernel(adm):
    rows, cols = np.empty(min(adm.shape), np.int64), np.empty(min(adm.shape), np.int64)
    k = fusion_kernel.disjoint_pairs(adm, rows, cols)
    return k, rows[:max(k, 0)], cols[:max(k, 0)]


def _check_disjoint(got, want, case):
    assert got[0] == want[0]
    if want[0] >= 0:
        np.testing.assert_array_equal(got[1], want[1])
        np.testing.assert_array_equal(got[2], want[2])


DISJOINT_PAIRS = Pair(
    "central_layer.fusion_kernel.disjoint_pairs",
    _disjoint_kernel,
    fusion_kernel_spec.disjoint_pairs,
    _check_disjoint,
    tuple((f"{shared}-seed{s}", functools.partial(_admissible, s, shared)) for s in range(4)
          for shared in ("disjoint", "row", "col"))
    + (("none-admissible", lambda: np.zeros((3, 4), bool)),),
)


def _yaw_sums(kind: str):
    """Cluster yaws atan2(ws, wc) and weight sums: no information (0), too little (> yaw_var_max),
    plenty; or angles at and beyond the ends of (-pi, pi] and a NaN."""
    if kind == "ends":
        a = np.array([np.pi, -np.pi, 0.0, 3 * np.pi, -2.5 * np.pi, np.nextafter(-np.pi, 0.0), np.nan])
        return a, np.ones(a.size), 1.0
    rng = np.random.default_rng(7)
    wsum = rng.uniform(0.5, 50, 12)
    wsum[0], wsum[1] = 0.0, 0.2
    return np.arctan2(rng.normal(size=12), rng.normal(size=12)), wsum, 1.0


def _cluster_yaws_kernel(case):
    yaw, wsum, vmax = case
    y, yv, ok = yaw.copy(), np.empty(yaw.size), np.empty(yaw.size, bool)
    fusion_kernel.cluster_yaws(y, wsum, vmax, yv, ok)
    return y, yv, ok


CLUSTER_YAWS = Pair(
    "central_layer.fusion_kernel.cluster_yaws",
    _cluster_yaws_kernel,
    lambda c: fusion_kernel_spec.cluster_yaws(*c),
    _check_arrays_equal,
    tuple((kind, functools.partial(_yaw_sums, kind)) for kind in ("weights", "ends")),
)


def _members(n_fused: int):
    """8 node persons of 3 fused ones (-1: none); n_fused 4: a fused person without members."""
    rng = np.random.default_rng(2)
    q_of = np.array([0, 1, -1, 1, 0, 2, -1, 1], np.int64)
    joints, stature = rng.normal(size=(8, 17, 3)), rng.uniform(1.5, 1.9, 8)
    return q_of, joints, stature, np.array(BONE_RATIO, float), 0.05, 0.015, n_fused


def _member_means_kernel(case):
    q_of, joints, stature, ratio, frac, smin, Q = case
    B = ratio.size
    init, st, bl, bs = np.empty((Q, 17, 3)), np.empty(Q), np.empty((Q, B)), np.empty((Q, B))
    ok = fusion_kernel.member_means(q_of, joints, stature, ratio, frac, smin, init, st, bl, bs)
    return ok, init, st, bl, bs


def _check_member_means(got, want, case):
    assert got[0] == want[0]
    for g, w in zip(got[1:], want[1:]):
        np.testing.assert_allclose(g, w, rtol=1e-13, atol=1e-15)
    if got[0]:  # as the edge node's anthropometry does it, bit for bit
        np.testing.assert_array_equal(got[3], bone_lengths_from_stature(got[2]))
        np.testing.assert_array_equal(got[4], bone_sigma(got[3], 0.05, 0.015))


MEMBER_MEANS = Pair(
    "central_layer.fusion_kernel.member_means",
    _member_means_kernel,
    lambda c: fusion_kernel_spec.member_means(*c),
    _check_member_means,
    (("three-fused", functools.partial(_members, 3)), ("one-without-members", functools.partial(_members, 4))),
)


def _table_case(seed: int):
    """30 rows (80 % persons) in 16 clusters, each non-empty; 10 % of the rows sent no views."""
    rng = np.random.default_rng(seed)
    n, N = 30, 16
    cid = np.concatenate([np.arange(N), rng.integers(0, N, n - N)])
    rng.shuffle(cid)
    is_p = rng.random(n) < 0.8
    person = np.full(n, -1, np.int64)
    person[is_p] = np.arange(is_p.sum())
    P = int(is_p.sum())
    yaw, yv, p_score = rng.uniform(-3, 3, n), rng.uniform(0.01, 1, n), rng.random(P)
    views = rng.random(n) < 0.9
    c_cls = rng.integers(0, 2, N)
    joints, jv = rng.normal(size=(P, 17, 3)), rng.random((P, 17)) < 0.8
    return yaw, yv, p_score, person, cid.astype(np.int64), views, c_cls.astype(np.int64), 0, joints, jv


def _cluster_table_kernel(case):
    N, P = case[6].shape[0], case[2].shape[0]
    ws, wc, wsum, best = (np.empty(N) for _ in range(4))
    count, mv, q_of = np.empty(N, np.int64), np.empty(N, np.int64), np.empty(P, np.int64)
    out_j, out_jv = np.empty((N, 17, 3)), np.empty((N, 17), bool)
    Q = fusion_kernel.cluster_table(*case, ws, wc, wsum, best, count, out_j, out_jv, mv, q_of)
    return Q, ws, wc, wsum, best, count, out_j, out_jv, mv[:Q], q_of


def _check_cluster_table(got, want, case):
    assert got[0] == want[0] and got[0] > 0  # fused clusters occur
    for k in (1, 2, 3):
        np.testing.assert_allclose(got[k], want[k], rtol=1e-12, atol=1e-12)
    for k in (4, 5, 6, 7, 8, 9):
        np.testing.assert_array_equal(got[k], want[k])
    assert np.any(want[5] == 1)  # one-person clusters occur too


CLUSTER_TABLE = Pair(
    "central_layer.fusion_kernel.cluster_table",
    _cluster_table_kernel,
    lambda c: fusion_kernel_spec.cluster_table(*c),
    _check_cluster_table,
    tuple((f"seed{s}", functools.partial(_table_case, s)) for s in range(4)),
)


def _multiview_case(with_nodes: bool):
    """12 clusters, 7 fused; cluster 0 without yaw information, cluster 1 with too little; three
    unusable MLE yaws (NaN, variance 0, variance inf)."""
    rng = np.random.default_rng(7)
    N, Q = 12, 7
    ws, wc, wsum = rng.normal(size=N), rng.normal(size=N), rng.uniform(0.5, 50, N)
    wsum[0] = 0.0
    wsum[1] = 0.2
    mv_cluster = rng.choice(np.arange(2, N), Q, replace=False).astype(np.int64)
    ok = rng.random(Q) < 0.8
    pos, joints, valid = rng.normal(size=(Q, 2)), rng.normal(size=(Q, 17, 3)), rng.random((Q, 17)) < 0.7
    yaw, yaw_var = rng.uniform(-np.pi, np.pi, Q), rng.uniform(1e-3, 0.5, Q)
    yaw[0], yaw_var[1], yaw_var[2] = np.nan, 0.0, np.inf
    out_p, out_j, out_jv = rng.normal(size=(N, 2)), rng.normal(size=(N, 17, 3)), rng.random((N, 17)) < 0.5
    return mv_cluster, ok, pos, joints, valid, yaw, yaw_var, 0.08**2, with_nodes, out_p, out_j, out_jv, ws, wc, wsum


def _merge_multiview_kernel(case):
    outs = tuple(np.array(a, copy=True) for a in case[9:])
    fusion_kernel.merge_multiview(*case[:9], *outs)
    return outs


MERGE_MULTIVIEW = Pair(
    "central_layer.fusion_kernel.merge_multiview",
    _merge_multiview_kernel,
    lambda c: fusion_kernel_spec.merge_multiview(*c),
    _check_arrays_equal,
    (("with-nodes-some-flipped", functools.partial(_multiview_case, True)),
     ("in-place-of-nodes", functools.partial(_multiview_case, False))),
)


def _assignment_case(seed: int):
    """A full Hungarian assignment of random costs with random admissible entries."""
    rng = np.random.default_rng(seed)
    N, M = (int(v) for v in rng.integers(1, 9, 2))
    adm = rng.random((N, M)) < 0.5
    rows, cols = linear_sum_assignment(rng.uniform(0, 10, (N, M)))
    return rows.astype(np.int64), cols.astype(np.int64), adm


def _split_kernel(case):
    rows, cols, adm = case
    pairs = np.empty((rows.size, 2), np.int64)
    free_r, free_c = np.empty(adm.shape[0], bool), np.empty(adm.shape[1], bool)
    k = fusion_kernel.split_assignment(rows, cols, adm, pairs, free_r, free_c)
    return k, pairs[:k], free_r, free_c


SPLIT_ASSIGNMENT = Pair(
    "central_layer.fusion_kernel.split_assignment",
    _split_kernel,
    lambda c: fusion_kernel_spec.split_assignment(*c),
    _check_arrays_equal,
    tuple((f"seed{s}", functools.partial(_assignment_case, s)) for s in range(5)),
)


def _track_case(seed: int, c: int):
    """Tracks and detections well separated (even seeds) or crowded (odd: two class-0 detections
    near each track); the gate of class c."""
    rng = np.random.default_rng(seed)
    crowded = seed % 2 == 1
    K_ = int(rng.integers(1, 8))
    x = np.zeros((K_, 5))
    x[:, :2] = rng.uniform(0, 0.5 if crowded else 30.0, (K_, 2))
    A = rng.normal(size=(K_, 5, 5)) * 0.1
    P = A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(5)
    near = np.arange(2 * K_) % K_ if crowded else rng.permutation(K_)[: rng.integers(0, K_ + 1)]
    pos = x[near, :2] + rng.normal(0, 0.02, (near.size, 2))
    cls = np.zeros(near.size, np.int64) if crowded else rng.integers(0, 2, near.size)
    return x, P, pos, covs(rng, near.size, scale=0.1), cls, c, 13.8


def _track_pairs_kernel(case):
    K_ = case[0].shape[0]
    rows, cols = np.empty(K_, np.int64), np.empty(K_, np.int64)
    k = fusion_kernel.disjoint_track_pairs(*case, rows, cols)
    return k, rows[:max(k, 0)], cols[:max(k, 0)]


DISJOINT_TRACK_PAIRS = Pair(
    "central_layer.fusion_kernel.disjoint_track_pairs",
    _track_pairs_kernel,
    lambda c: fusion_kernel_spec.disjoint_track_pairs(*c),
    _check_disjoint,
    tuple((f"{'crowded' if s % 2 else 'separated'}-seed{s}-class{c}", functools.partial(_track_case, s, c))
          for s in range(8) for c in (0, 1)),
)


# ---------------------------------------------------------------- central_layer.fusion_kernel (cross-node clustering)
def _clustering_case(seed: int):
    rng = np.random.default_rng(seed)
    pos, cov, cls, offs = scene(rng, n_nodes=int(rng.integers(1, 5)))
    if seed == 3:  # a node with no detections in the middle
        pos[0], cov[0], cls[0] = np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0, int)
        offs = np.concatenate([[0], np.cumsum([p.shape[0] for p in pos])])
    return (np.concatenate(pos), np.concatenate(cov), np.concatenate(cls), offs), (pos, cov, cls)


def _crowded_case(seed: int):
    return crowded_scene(np.random.default_rng(100 + seed)), None


def _check_clustering(got, want, case):
    assert np.array_equal(got.cid, want.cid) and np.array_equal(got.cls, want.cls)
    assert (got.cid >= 0).all() and got.n == want.n
    np.testing.assert_allclose(got.position, want.position, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got.cov, want.cov, rtol=1e-12, atol=1e-15)
    if case[1] is not None:  # the list form: every detection once, at most one per node per cluster, classes agree
        pos, cov, cls = case[1]
        cl = cluster_across_nodes(pos, cov, cls, gate_chi2=13.8, gate_m=0.8)
        every = sorted((k, i) for k in range(len(pos)) for i in range(pos[k].shape[0]))
        assert sorted(m for c in cl for m in c) == every
        for c in cl:
            assert len({k for k, _ in c}) == len(c)
            assert len({int(cls[k][i]) for k, i in c}) == 1


CLUSTERING = Pair(
    "central_layer.fusion_kernel.merge_node",
    lambda c: cluster_rows(*c[0], gate_chi2=13.8, gate_m=0.8),
    lambda c: fusion_kernel_spec.cluster_rows(*c[0], gate_chi2=13.8, gate_m=0.8),
    _check_clustering,
    tuple((f"nodes-seed{s}", functools.partial(_clustering_case, s)) for s in range(8))
    # objects closer than the gate: competing pairs go back to the Hungarian assignment
    + tuple((f"crowded-seed{s}", functools.partial(_crowded_case, s)) for s in range(6)),
)


# ---------------------------------------------------------------- central_layer.planning.qp_kernel
L_F = L_R = 1.2


def _rollout_draw(rng, k):
    x0 = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi)])
    u = np.column_stack([rng.uniform(-0.7, 0.7, (20, 2)), rng.uniform(-1.6, 1.6, (20, 2))])  # past +-pi/2: clipped
    return x0, u


def _rollout_kernel(case):
    x0, u = case
    xbar, A, B = np.empty((21, 3)), np.empty((20, 3, 3)), np.empty((20, 3, 4))
    qp_kernel.linearised_rollout(x0, u, L_F, L_R, 0.1, kin.STEER_EPS, xbar, A, B)
    return xbar, A, B


def _check_rollout(got, want, case):
    np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-11)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got[2], want[2], rtol=1e-9, atol=1e-9)


_ROLLOUTS = _stream(0, 20, _rollout_draw)
ROLLOUT = Pair(
    "central_layer.planning.qp_kernel.linearised_rollout",
    _rollout_kernel,
    lambda c: qp_kernel_spec.linearised_rollout(*c, L_F, L_R, 0.1),
    _check_rollout,
    tuple((f"steer-beyond-pi/2-{k}", functools.partial(_ROLLOUTS, k)) for k in range(20)),
)

_FIELDS = {"ps": PersonalSpaceField(1.0, 0.5, 4.0), "symmetric": SymmetricField(0.9)}
_BODY = footprint_border_points(2.6, 1.0, 0.4)
_CUTOFF = 5.0


def _field_draw(rng, k):
    K, H = 20, int(rng.integers(1, 12))
    xs = np.column_stack([np.cumsum(rng.uniform(0, 0.08, K)), rng.normal(0, 0.1, K), rng.normal(0, 0.2, K)])
    humans = np.column_stack([rng.uniform(-3, 12, H), rng.uniform(-2, 2, H), rng.uniform(-np.pi, np.pi, H),
                              rng.uniform(0, 1.2, H), rng.normal(0, 0.2, H)])
    return xs, predict_cvtr(humans, K, 0.1)


_FIELD_CASES = {name: _stream(1, 10, _field_draw) for name in _FIELDS}


def _field_kernel(case):
    name, (xs, hp) = case
    kind, params = qp_kernel_spec.field_kind(_FIELDS[name])
    grad, hess = np.empty((xs.shape[0], 3)), np.empty((xs.shape[0], 3, 3))
    qp_kernel.field_gauss_newton(xs, _BODY, hp, kind, params, 15.0, _CUTOFF, grad, hess)
    return grad, hess


def _check_field(got, want, case):
    np.testing.assert_allclose(got[0], want[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-9, atol=1e-12)


FIELD = Pair(
    "central_layer.planning.qp_kernel.field_gauss_newton",
    _field_kernel,
    lambda c: qp_kernel_spec.field_gauss_newton(c[1][0], _BODY, c[1][1], _FIELDS[c[0]], 15.0, _CUTOFF),
    _check_field,
    tuple((f"{name}-{k}", functools.partial(lambda n, k: (n, _FIELD_CASES[n](k)), name, k))
          for name in _FIELDS for k in range(10)),
)

_CLEARANCE_SHAPES = ((0, 8), (3, 8), (8, 8), (14, 8), (5, 2))  # (H people, Hc rows per step)


def _clearance_draw(rng, k):
    H, Hc = _CLEARANCE_SHAPES[k]
    K = 20
    xs = np.column_stack([rng.uniform(0, 3, K), rng.normal(0, 0.2, K), rng.uniform(-np.pi, np.pi, K)])
    hp = np.concatenate([xs[:, None, :2] + rng.uniform(-7, 7, (K, H, 2)), np.zeros((K, H, 1))], -1)
    if H:
        hp[:, 0, :2] = xs[:, :2] + 0.2 * rng.normal(size=(K, 2))  # one person inside the footprint
    return xs, np.ascontiguousarray(hp), Hc


_CLEARANCE = _stream(2, len(_CLEARANCE_SHAPES), _clearance_draw)
_HALF_L, _HALF_W, _NEED = 1.3, 0.5, 0.4


def _clearance_kernel(case):
    xs, hp, Hc = case
    vals, ub = np.empty((xs.shape[0], Hc, 3)), np.empty((xs.shape[0], Hc))
    qp_kernel.human_clearance_rows(xs, hp, _HALF_L, _HALF_W, _NEED, HUMAN_ACTIVE_RANGE_M, INF, vals, ub)
    return vals, ub


def _check_clearance(got, want, case):
    np.testing.assert_allclose(got[0], want[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-12, atol=1e-12)


CLEARANCE = Pair(
    "central_layer.planning.qp_kernel.human_clearance_rows",
    _clearance_kernel,
    lambda c: qp_kernel_spec.human_clearance_rows(c[0], c[1], _HALF_L, _HALF_W, _NEED, HUMAN_ACTIVE_RANGE_M, INF,
                                                  c[2]),
    _check_clearance,
    tuple((f"{H}-people-{Hc}-rows", functools.partial(_CLEARANCE, k)) for k, (H, Hc) in enumerate(_CLEARANCE_SHAPES)),
)


# ---------------------------------------------------------------- central_layer.planning.safety_kernel.first_safe
_SAFETY_FILTER = functools.cache(lambda: BrakingSafetyFilter(RobotConfig(), 0.1, SafetyConfig()))
_SAFETY = _stream(7, 300, lambda rng, k: safety_instance(rng))
_SAFETY_CHUNK = 50


def _safety_checks(chunk: int):
    """Candidates of the random checks chunk*50 ... (chunk+1)*50 - 1: (pose, u_prev, cands, people, std)
    with the reachable people only, as `BrakingSafetyFilter.check` passes them to the kernel."""
    f = _SAFETY_FILTER()
    out = []
    for k in range(chunk * _SAFETY_CHUNK, (chunk + 1) * _SAFETY_CHUNK):
        pose, u_prev, u, h, std = _SAFETY(k)
        s = f.stop_input(u_prev)
        cands = np.ascontiguousarray(s[None] + f.alphas[:, None] * (u - s)[None])
        near = f.reachable(pose, h, std)
        out.append((pose, u_prev, cands, np.ascontiguousarray(h[near]), np.ascontiguousarray(std[near])))
    return out


def _safety_edges():
    """No people; a person beside a standing bed; a person right in front of a fast one."""
    f = _SAFETY_FILTER()
    pose = np.array([1.0, 0.0, 0.0])
    out = []
    for v, person in ((0.0, None), (0.0, [2.0, 0.8, 0.0, 0.0, 0.0]), (0.7, [2.6, 0.0, np.pi, 1.0, 0.0])):
        u_prev = np.array([v, v, 0.0, 0.0])
        s = f.stop_input(u_prev)
        u = np.array([0.7, 0.7, 0.0, 0.0])
        cands = np.ascontiguousarray(s[None] + f.alphas[:, None] * (u - s)[None])
        h = np.zeros((0, 5)) if person is None else np.array([person])
        out.append((pose, u_prev, cands, h, np.zeros(len(h))))
    return out


def _first_safe_kernel(checks):
    f, rows = _SAFETY_FILTER(), []
    for pose, u_prev, cands, h, std in checks:
        out = np.empty(2)
        i = safety_kernel.first_safe(pose, u_prev, cands, h, std, f._params, out)
        rows.append((i, out[0], out[1]))
    return np.array(rows)


def _first_safe_spec(checks):
    """The first candidate the spec finds safe (C if none), its smallest clearance while moving and
    its stop time (of the last candidate if none is safe)."""
    f, rows = _SAFETY_FILTER(), []
    for pose, u_prev, cands, h, std in checks:
        unsafe, nearest, v = safety_kernel_spec.unsafe(f, pose, u_prev, cands, h, std)
        ok = np.flatnonzero(~unsafe)
        i = int(ok[0]) if len(ok) else len(cands)
        j = min(i, len(cands) - 1)
        rows.append((i, nearest[j], f._stop_time(v[j:j + 1])[0]))
    return np.array(rows)


def _check_first_safe(got, want, case):
    np.testing.assert_array_equal(got[:, 0], want[:, 0])
    np.testing.assert_allclose(got[:, 1:], want[:, 1:], rtol=0, atol=1e-9)


FIRST_SAFE = Pair(
    "central_layer.planning.safety_kernel.first_safe",
    _first_safe_kernel,
    _first_safe_spec,
    _check_first_safe,
    tuple((f"random-{k}", functools.partial(_safety_checks, k)) for k in range(300 // _SAFETY_CHUNK))
    + (("no-people-standing-fast", _safety_edges),),
)


PAIRS = (NEWTON, DERIVATIVES, FACTOR_SOLVE, CENTRES, QUADRATIC, CENTRED, INV3, RAY_AXIS, START,  # edge_node.pose
         BACKPROJECT, CLUSTER,                                                                     # edge_node
         TRANSITION, WRAP, PREDICT, UPDATE, COMBINE, YAW_GATE,                                     # tracking_kernel
         GATED, DETECTION_ROWS, CLUSTERING, SKELETON_POSES, FRAME_ROWS, DISJOINT_PAIRS,           # fusion_kernel
         CLUSTER_YAWS, MEMBER_MEANS, CLUSTER_TABLE, MERGE_MULTIVIEW, SPLIT_ASSIGNMENT, DISJOINT_TRACK_PAIRS,
         ROLLOUT, FIELD, CLEARANCE, FIRST_SAFE)                                                    # planning
_CASES = [pytest.param(p, build, id=f"{p.kernel.rsplit('.', 1)[1]}-{cid}") for p in PAIRS for cid, build in p.cases]


@pytest.mark.parametrize("pair, build", _CASES)
def test_kernel_equals_its_spec(pair: Pair, build):
    case = build()
    pair.check(pair.run(case), pair.spec(case), case)


def _perturbed(result):
    """The result with its first array (or number) changed: a float array by 1e-3 of its scale at
    its first finite entry, an integer or bool array at its first entry."""
    if dataclasses.is_dataclass(result):
        for fld in dataclasses.fields(result):
            v = getattr(result, fld.name)
            if isinstance(v, np.ndarray) and v.dtype.kind == "f" and v.size:
                return dataclasses.replace(result, **{fld.name: _perturbed(v)})
    if isinstance(result, tuple):
        return (_perturbed(result[0]),) + result[1:]
    a = np.array(result, copy=True)
    flat = a.reshape(-1)
    if a.dtype.kind == "f":
        k = int(np.flatnonzero(np.isfinite(flat))[0])
        flat[k] += 1e-3 * max(1.0, float(np.abs(flat[np.isfinite(flat)]).max()))
    elif a.dtype.kind == "b":
        flat[0] = ~flat[0]
    else:
        flat[0] += 1
    return a


@pytest.mark.parametrize("pair", PAIRS, ids=[p.kernel for p in PAIRS])
def test_every_check_rejects_a_perturbed_result(pair: Pair):
    """Each pair's check fails on the kernel's own result with one entry changed (so an equality
    that holds is not an empty check)."""
    case = pair.cases[0][1]()
    got = pair.run(case)
    with pytest.raises(AssertionError):
        pair.check(_perturbed(got), got, case)


def test_tracking_update_scratch_layout_tiles_its_array():
    """`tracking_kernel._update_track`'s scratch blocks (offset, length) follow one another without
    gap or overlap, their lengths are their shapes' sizes (NX = 5 states, NZ = 3 measured), and
    the combination's difference vector reuses the front (nu and S, dead by then)."""
    tk = tracking_kernel
    blocks = [(tk.SC_NU, tk.SC_NU_LEN, (tk.NZ,)), (tk.SC_S, tk.SC_S_LEN, (tk.NZ, tk.NZ)),
              (tk.SC_SI, tk.SC_SI_LEN, (tk.NZ, tk.NZ)), (tk.SC_K, tk.SC_K_LEN, (tk.NX, tk.NZ)),
              (tk.SC_IKH, tk.SC_IKH_LEN, (tk.NX, tk.NX)), (tk.SC_KR, tk.SC_KR_LEN, (tk.NX, tk.NZ))]
    end = 0
    for offset, length, shape in blocks:
        assert offset == end and length == int(np.prod(shape))
        end = offset + length
    assert end == tk.UPDATE_SCRATCH_SIZE == 76 and (tk.NX, tk.NZ) == (5, 3)
    assert tk.SC_COMBINE_D + tk.SC_COMBINE_D_LEN <= tk.SC_SI and tk.SC_COMBINE_D_LEN == tk.NX
