"""Pose MLE (paper eq. 7): refine every person's 17 joints from per-view
back-projected Gaussians, bone lengths and LiDAR joint constraints.

For person p with joints x_j (17 x 3 = 51 unknowns) minimise

    C(x) = sum_views sum_j (x_j - mu_vj)^T Sigma_vj^-1 (x_j - mu_vj)          camera views
         + sum_bones (|x_a - x_b| - l_ab)^2 / s_ab^2                          bone lengths
         + sum_j (x_j - mu_Lj)^T Sigma_Lj^-1 (x_j - mu_Lj)                    LiDAR
         + sum_{j unobserved} |x_j - x0_j|^2 / s_u^2                          (weak prior, see below)

The quadratic terms collapse to x_j^T A_j x_j - 2 b_j^T x_j + c_j with
A_j = sum Sigma^-1, b_j = sum Sigma^-1 mu. A joint that no view and no LiDAR
observed only hangs on its bones (a rank-deficient Hessian): it gets a weak
isotropic prior (s_u = `unobserved_sigma`, default 0.5 m) around the start, so
the problem stays well posed; observed joints carry no prior.

Solver: damped Newton (Levenberg-Marquardt scaling lambda diag(H)) with the
*exact* Hessian, batched over people. The bone term r = |d| - l, u = d/|d| has

    grad_a (r^2/s^2) = 2 r u / s^2,
    Hess_aa = 2/s^2 [u u^T + (r/|d|) (I - u u^T)] = Hess_bb = -Hess_ab,

whose transverse part (the curvature along the viewing rays that plain
Gauss-Newton drops) is negative for compressed bones (r < 0). PD guard: the
exact damped Hessian is Cholesky-tested; if that fails, compressed bones'
transverse curvature is clipped at 0 (per-term PSD projection, "projected
Newton"), which with the positive definite data terms is always PD. Steps that
do not lower the cost are rejected and the damping raised.

The solver runs person by person in `mle_kernel` (numba), where the Hessian
stays in its 3x3 block form (17 joint blocks + one block per bone) and each
damped system is solved by a block Cholesky in a leaves-first elimination order
with fill only inside the torso cycle (~2 kflop, not a dense 51x51
factorisation); it stops a person before evaluating a step whose predicted gain
is <= tol x cost. Its numpy specification (the dense batched form, one LAPACK
dposv per person) is tests/reference/mle_kernel_spec.py. No bone
joins the face (joints 0-4) to the body, so the Laplace covariance inverts a
(15, 15) and a (36, 36) block (the kernel: from the same block factor; a caller
that needs only the covariance G Cov G^T of r linear functions G (r, 51) of the
joints, like the yaw's, passes `cov_map` and the kernel does r solves with the
factor instead of inverting it). The data terms (`quadratic_data`) and the
start's candidate search (`start_kernel`) are compiled too; the kernels load
from numba's on-disk cache at import (`edge_node.warmup` and `central_layer.warmup`
also touch the lazily loaded ones).

The back-projected Gaussians are ~30x longer along each ray than across, so
the start matters: `initial_pose` slides every view's mean along its ray
(the dominant eigenvector of its covariance) to the vertical through the
person's centre (the "column" start).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge_node.pose import mle_kernel as _kernel
from edge_node.pose import start_kernel as _start_kernel
from edge_node.pose.anthropometry import BONE_RATIO, GAIT_HEIGHT_SHIFT, HEIGHT_RATIO, stride_templates
from schemas.skeleton import (
    BONES, L_ANKLE, L_EAR, L_EYE, L_HIP, L_KNEE, L_SHOULDER, NOSE, NUM_JOINTS, R_ANKLE, R_EAR, R_EYE, R_HIP, R_KNEE,
    R_SHOULDER,
)

NJ = NUM_JOINTS
NB = len(BONES)
_IA = np.array([a for a, _ in BONES])
_IB = np.array([b for _, b in BONES])
# Incidence E (B, 17): +1 at a, -1 at b.
_E = np.zeros((NB, NJ))
_E[np.arange(NB), _IA] = 1.0
_E[np.arange(NB), _IB] = -1.0
_ET = np.ascontiguousarray(_E.T)  # (17, B)
_EYE3 = np.eye(3)


@dataclass
class PoseRefinement:
    """Result of `refine_poses` for P people.

    joints (P, 17, 3), valid (P, 17) (joint observed by a view or LiDAR),
    cost (P,) final eq.-7 cost, iterations (P,), converged (P,),
    covariance (P, 51, 51) = (Hessian / 2)^-1 at the solution (Laplace approximation; the
    PD-guarded Hessian where the exact one is not positive definite), or, if `refine_poses`
    was given cov_map G (P, r, 51), only its projection G_p Cov_p G_p^T (P, r, r).
    """

    joints: np.ndarray
    valid: np.ndarray
    cost: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    covariance: np.ndarray

    def joint_cov(self) -> np.ndarray:
        """Marginal covariance of each joint (P, 17, 3, 3) (needs the full covariance)."""
        p = self.joints.shape[0]
        if self.covariance.shape[1:] != (3 * NJ, 3 * NJ):
            raise ValueError("joint_cov needs the full covariance (refine_poses without cov_map)")
        c = self.covariance.reshape(p, NJ, 3, NJ, 3)
        return c[:, np.arange(NJ), :, np.arange(NJ), :].transpose(1, 0, 2, 3)


@dataclass
class QuadraticData:
    """Collapsed quadratic data terms of eq. 7: A (P, 17, 3, 3), b (P, 17, 3), c (P,), observed (P, 17)."""

    A: np.ndarray
    b: np.ndarray
    c: np.ndarray
    observed: np.ndarray


def _check(name: str, arr: np.ndarray, shape: tuple) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if arr.dtype != bool and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf; absent data must be masked by a *_valid array")
    return arr


def _inv3(m: np.ndarray) -> np.ndarray:
    """Inverse of 3x3 matrices (..., 3, 3) by the adjugate, inv = adj(m) / det(m),
    det = m_00 adj_00 + m_01 adj_10 + m_02 adj_20 (inf / NaN where singular); compiled
    (`mle_kernel.inv3_batch`)."""
    m = np.asarray(m, dtype=float)
    return _kernel.inv3_batch(np.ascontiguousarray(m.reshape(-1, 3, 3))).reshape(m.shape)


def quadratic_data(
    view_mean, view_cov, view_valid, view_person, n_persons, lidar_mean, lidar_cov, lidar_valid,
    lidar_person=None,
) -> QuadraticData:
    """Sum every view's and the LiDAR's Gaussians per person joint (the quadratic part of eq. 7):
    A_j = sum Sigma^-1, b_j = sum Sigma^-1 mu, c = sum mu^T Sigma^-1 mu (`mle_kernel.quadratic_sums`;
    invalid joints and covariances without a finite positive definite inverse are ignored).
    LiDAR: (P, 17, ...) one set per person, or (L, 17, ...) sets with their person lidar_person (L,).
    Checks shapes, finiteness and indices (`_quadratic_sums` is the unchecked sum)."""
    v = np.asarray(view_mean).shape[0]
    p = int(n_persons)
    view_mean = _check("view_mean", np.asarray(view_mean, dtype=float), (v, NJ, 3))
    view_cov = _check("view_cov", np.asarray(view_cov, dtype=float), (v, NJ, 3, 3))
    view_valid = _check("view_valid", np.asarray(view_valid, dtype=bool), (v, NJ))
    view_person = _check("view_person", np.asarray(view_person).astype(np.int64), (v,))
    if v and (view_person.min() < 0 or view_person.max() >= p):
        raise ValueError(f"view_person must index persons 0..{p - 1}, got range {view_person.min()}..{view_person.max()}")
    if lidar_mean is not None:
        if lidar_person is None:
            lidar_person = np.arange(p, dtype=np.int64)
        n_l = np.asarray(lidar_person).shape[0]
        lidar_person = _check("lidar_person", np.asarray(lidar_person).astype(np.int64), (n_l,))
        if n_l and (lidar_person.min() < 0 or lidar_person.max() >= p):
            raise ValueError(f"lidar_person must index persons 0..{p - 1}")
        lidar_mean = _check("lidar_mean", np.asarray(lidar_mean, dtype=float), (n_l, NJ, 3))
        lidar_cov = _check("lidar_cov", np.asarray(lidar_cov, dtype=float), (n_l, NJ, 3, 3))
        lidar_valid = _check("lidar_valid", np.asarray(lidar_valid, dtype=bool), (n_l, NJ))
    return _quadratic_sums(view_mean, view_cov, view_valid, view_person, p, lidar_mean, lidar_cov, lidar_valid,
                           lidar_person)


def _quadratic_sums(view_mean, view_cov, view_valid, view_person, p: int, lidar_mean, lidar_cov, lidar_valid,
                    lidar_person=None) -> QuadraticData:
    """`quadratic_data` of arrays of the right shapes, finite and in range, without checking them
    (only converted to the kernel's dtypes, a no-op for arrays that have them); no LiDAR: all None."""
    c = np.ascontiguousarray
    if lidar_mean is None:
        lidar_mean, lidar_cov, lidar_valid, lidar_person = _NO_LIDAR
    elif lidar_person is None:
        lidar_person = np.arange(p, dtype=np.int64)
    A, b, cc, observed = _kernel.quadratic_sums(
        c(view_mean, dtype=float), c(view_cov, dtype=float), c(view_valid, dtype=bool),
        c(view_person, dtype=np.int64), p, c(lidar_mean, dtype=float), c(lidar_cov, dtype=float),
        c(lidar_valid, dtype=bool), c(lidar_person, dtype=np.int64))
    return QuadraticData(A, b, cc, observed)


_NO_LIDAR = (np.zeros((0, NJ, 3)), np.zeros((0, NJ, 3, 3)), np.zeros((0, NJ), bool), np.zeros(0, np.int64))


class _Problem:
    """Eq. 7 for P people with fixed data; cost, gradient and Hessian of x (P, 51).

    The quadratic part is kept in centred form sum_j (x_j - m_j)^T A_j (x_j - m_j) + k
    with m_j = A_j^-1 b_j, k = c - sum_j b_j^T m_j (no cancellation between large terms).
    """

    def __init__(self, q: QuadraticData, bone_lengths, bone_sigma, init: np.ndarray, unobserved_sigma: float,
                 check: bool = True):
        """check False: bone_lengths and bone_sigma are known finite and bone_sigma > 0 (not re-checked)."""
        p = q.A.shape[0]
        # weak prior |x_j - x0_j|^2 / s_u^2 on unobserved joints: A += wu I, b += wu x0, c += wu |x0|^2;
        # then m_j = A_j^-1 b_j (P, 17, 3), k = c - sum_j b_j^T m_j (P,)
        A, m, k = _kernel.centred_form(q.A, q.b, q.c, q.observed, np.ascontiguousarray(init, dtype=float),
                                       1.0 / unobserved_sigma**2)
        self.p = p
        self.observed = q.observed
        self.m = m.reshape(p, 3 * NJ)
        self.k = k
        self.A = A
        # (P, B) arrays as they are, others broadcast (np.broadcast_to alone costs microseconds)
        l, s = np.asarray(bone_lengths, dtype=float), np.asarray(bone_sigma, dtype=float)
        self.l = (l if l.shape == (p, NB) else np.broadcast_to(l, (p, NB))).copy()
        s = s if s.shape == (p, NB) else np.broadcast_to(s, (p, NB))
        if check and (np.any(s <= 0) or not np.all(np.isfinite(s))):
            raise ValueError("bone_sigma must be finite and > 0")
        if check and not np.all(np.isfinite(self.l)):
            raise ValueError("bone_lengths must be finite")
        self.w = 1.0 / s**2  # (P, B)
        self.w2 = 2.0 * self.w

    @property
    def Ad2diag(self) -> np.ndarray:
        """The 3x3 blocks of 2 A, joint by joint (P, 153) (built on first use, for the numpy path)."""
        if "_Ad2diag" not in self.__dict__:
            self._Ad2diag = (2.0 * self.A).reshape(self.p, 9 * NJ)
        return self._Ad2diag

    @property
    def Ad2(self) -> np.ndarray:
        """2 A, block diagonal, (P, 51, 51) (built on first use, for the numpy path)."""
        if "_Ad2" not in self.__dict__:
            Ad2 = np.zeros((self.p, (3 * NJ) ** 2))
            Ad2[:, _IDX_DIAG] = self.Ad2diag
            self._Ad2 = Ad2.reshape(self.p, 3 * NJ, 3 * NJ)
        return self._Ad2

    @property
    def Ad(self) -> np.ndarray:
        """A as a block-diagonal (P, 51, 51) matrix."""
        return 0.5 * self.Ad2

    def select(self, idx: np.ndarray) -> "_Problem":
        out = object.__new__(_Problem)
        for name in ("observed", "m", "k", "A", "l", "w", "w2", "_Ad2", "_Ad2diag"):
            if name in self.__dict__:
                setattr(out, name, getattr(self, name)[idx])
        out.p = int(np.asarray(idx).size) if np.asarray(idx).dtype != bool else int(np.sum(idx))
        return out

    def cost(self, x: np.ndarray) -> np.ndarray:
        """x (P, 51) -> cost (P,)."""
        e = x - self.m
        data = 0.5 * np.einsum("pi,pi->p", e, np.matmul(self.Ad2, e[..., None])[..., 0])
        d = np.matmul(_E, x.reshape(self.p, NJ, 3))  # (P, B, 3) = x_a - x_b
        r = np.sqrt(np.einsum("pbk,pbk->pb", d, d)) - self.l
        return data + self.k + np.einsum("pb,pb->p", self.w, r * r)

    def derivatives(self, x: np.ndarray, exact: np.ndarray | bool = False):
        """-> (cost (P,), grad (P, 51), Hessian (P, 51, 51)) of eq. 7 at x (P, 51).

        exact (bool or (P,) bool) True: the exact Hessian. False: the exact Hessian of every
        term except that a compressed bone's negative transverse curvature
        2 w (r/|d|) (I - u u^T), r < 0, is clipped to 0 (per-term PSD projection, the PD
        guard), so the Hessian is positive definite whenever the data terms are.
        """
        p = self.p
        e = x - self.m
        ge = np.matmul(self.Ad2, e[..., None])[..., 0]  # 2 A (x - m)
        d = np.matmul(_E, x.reshape(p, NJ, 3))  # (P, B, 3) = x_a - x_b
        n = np.sqrt(np.vecdot(d, d))
        n += 1e-12
        r = n - self.l
        wr = self.w2 * r
        cost = 0.5 * (np.vecdot(ge, e) + np.vecdot(wr, r)) + self.k
        u = d / n[..., None]
        grad = ge + np.matmul(_ET, wr[..., None] * u).reshape(p, 3 * NJ)
        if exact is True:
            t = r / n
        elif exact is False:
            t = np.maximum(r, 0.0) / n
        else:
            t = np.where(np.asarray(exact, dtype=bool)[:, None], r, np.maximum(r, 0.0)) / n
        # Hess_aa = 2 w [u u^T + t (I - u u^T)] = 2 w [(1 - t) u u^T + t I] = Hess_bb = -Hess_ab
        wt = self.w2 * t
        M = ((self.w2 - wt)[..., None, None] * (u[..., :, None] * u[..., None, :])).reshape(p, NB, 9)
        M[..., ::4] += wt[..., None]  # + wt I (entries 0, 4, 8 of the row-major 3x3)
        return cost, grad, _assemble(self.Ad2diag, M)


_DEG = np.abs(_E).T  # (17, B): bones at each joint


def _block_index(ja: np.ndarray, jb: np.ndarray) -> np.ndarray:
    """Flat indices into a (51, 51) matrix of the 3x3 blocks (ja[k], jb[k]), shape (K * 9,)."""
    r = 3 * ja[:, None, None] + np.arange(3)[None, :, None]
    c = 3 * jb[:, None, None] + np.arange(3)[None, None, :]
    return (r * (3 * NJ) + c).reshape(-1)


_IDX_DIAG = _block_index(np.arange(NJ), np.arange(NJ))
_IDX_AB = _block_index(_IA, _IB)
_IDX_BA = _block_index(_IB, _IA)
_IDX_BONE = np.concatenate([_IDX_DIAG, _IDX_AB, _IDX_BA])  # every entry of a Hessian that can be non-zero
_FLAT_DIAG = slice(None, None, 3 * NJ + 1)  # the diagonal of a flattened (51, 51) matrix


def _assemble(Ad2diag: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Hessian (P, 51, 51) = 2 A (block diagonal, its blocks Ad2diag (P, 17 * 9)) + bone blocks:
    +M_b on the blocks (a, a) and (b, b), -M_b on (a, b) and (b, a) (M_b symmetric, M (P, B, 9)
    row-major). Every other entry is 0; all entries are written by one np.put."""
    p = M.shape[0]
    diag = Ad2diag + np.matmul(_DEG, M).reshape(p, -1)  # 2 A_j + sum of M over joint j's bones
    off = -M.reshape(p, -1)
    H = np.zeros((p, (3 * NJ) ** 2))
    flat = _IDX_BONE if p == 1 else (np.arange(p)[:, None] * (3 * NJ) ** 2 + _IDX_BONE).reshape(-1)
    np.put(H, flat, np.concatenate([diag, off, off], axis=1))
    return H.reshape(p, 3 * NJ, 3 * NJ)


def refine_poses(
    view_mean,
    view_cov,
    view_valid,
    view_person,
    n_persons,
    lidar_mean,
    lidar_cov,
    lidar_valid,
    bone_lengths,
    bone_sigma,
    init,
    *,
    max_iter: int = 50,
    tol: float = 1e-9,
    unobserved_sigma: float = 0.5,
    lidar_person=None,
    cov_map=None,
) -> PoseRefinement:
    """Minimise eq. 7 for every person (see module docstring).

    view_mean (V, 17, 3), view_cov (V, 17, 3, 3), view_valid (V, 17), view_person (V,) in 0..P-1,
    n_persons P, lidar_mean (P, 17, 3) / lidar_cov (P, 17, 3, 3) / lidar_valid (P, 17) or all None,
    bone_lengths and bone_sigma (P, len(BONES)) or broadcastable, init (P, 17, 3);
    lidar_person (L,): with it the LiDAR arrays are (L, 17, ...) constraint sets, set i of
    person lidar_person[i] (several nodes' LiDAR for one person).
    Stops per person when an accepted step lowers the cost by <= tol x cost, or when the
    model predicts less than that; `converged` is False for people that hit max_iter.
    cov_map G (P, r, 51) or None: with it `covariance` is only the projected Laplace covariance
    G_p Cov_p G_p^T (P, r, r) (the compiled kernel then solves r systems instead of inverting
    the Hessian), e.g. the covariance of r linear functions of the joints.
    """
    p = int(n_persons)
    if p < 0:
        raise ValueError(f"n_persons must be >= 0, got {n_persons}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    init = _check("init", np.asarray(init, dtype=float), (p, NJ, 3))
    if cov_map is not None:
        cov_map = np.asarray(cov_map, dtype=float)
        r = cov_map.shape[1] if cov_map.ndim == 3 else 0
        cov_map = np.ascontiguousarray(_check("cov_map", cov_map, (p, r, 3 * NJ)))
    q = quadratic_data(view_mean, view_cov, view_valid, view_person, p, lidar_mean, lidar_cov, lidar_valid,
                       lidar_person)
    return _solve(q, bone_lengths, bone_sigma, init, max_iter, tol, unobserved_sigma, cov_map, True)


def refine_poses_checked(
    view_mean, view_cov, view_valid, view_person, n_persons, lidar_mean, lidar_cov, lidar_valid, bone_lengths,
    bone_sigma, init, *, max_iter: int = 50, tol: float = 1e-9, unobserved_sigma: float = 0.5,
    lidar_person=None, cov_map=None,
) -> PoseRefinement:
    """`refine_poses` (compiled) for a caller whose arrays are already checked: shapes as there, every
    float finite (e.g. decoded by the wire codec, which rejects NaN / inf), view_person and
    lidar_person in 0..P-1, bone_sigma > 0, max_iter >= 1. Nothing is re-checked (the checks cost
    about as much as the data sums of a 4-node instant); the arrays are only converted to the
    kernels' dtypes (no copy when they have them)."""
    p = int(n_persons)
    init = np.asarray(init, dtype=float)
    if cov_map is not None:
        cov_map = np.ascontiguousarray(cov_map, dtype=float)
    q = _quadratic_sums(view_mean, view_cov, view_valid, view_person, p, lidar_mean, lidar_cov, lidar_valid,
                        lidar_person)
    return _solve(q, bone_lengths, bone_sigma, init, max_iter, tol, unobserved_sigma, cov_map, False)


def _solve(q: QuadraticData, bone_lengths, bone_sigma, init: np.ndarray, max_iter: int, tol: float,
           unobserved_sigma: float, cov_map: np.ndarray | None, check: bool) -> PoseRefinement:
    """The solve of `refine_poses` on the data sums q of P people, init (P, 17, 3), cov_map (P, r, 51)
    (C-contiguous) or None; check: whether to check the bone lengths and sigmas (`_Problem`)."""
    p = init.shape[0]
    if p == 0:
        z = np.zeros(0)
        r = 3 * NJ if cov_map is None else cov_map.shape[1]
        return PoseRefinement(init.copy(), np.zeros((0, NJ), bool), z, np.zeros(0, int), np.zeros(0, bool),
                              np.zeros((0, r, r)))
    prob = _Problem(q, bone_lengths, bone_sigma, init, unobserved_sigma, check)
    return _newton_compiled(prob, init, max_iter, tol, cov_map)


_S = _kernel.elimination_structure(BONES, NJ)  # block structure of the Cholesky factor (see mle_kernel)
_IA64, _IB64 = _IA.astype(np.int64), _IB.astype(np.int64)
_NO_MAP = np.zeros((0, 0, 3 * NJ))  # newton_batch's unused G without a cov_map


def project_covariance(G: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """G Cov G^T (P, r, r) of maps G (P, r, 51) and covariances Cov (P, 51, 51), two batched
    matrix products (a three-operand einsum would loop naively over all five indices)."""
    return np.matmul(np.matmul(G, cov), np.swapaxes(G, 1, 2))


def _newton_compiled(prob: _Problem, init: np.ndarray, max_iter: int, tol: float,
                     cov_map: np.ndarray | None = None) -> PoseRefinement:
    """The damped Newton of eq. 7 in the compiled block-sparse kernel (`mle_kernel.newton_batch`).
    init (P, 17, 3), cov_map (P, r, 51) (C-contiguous) or None (see `refine_poses`). Covariances
    the kernel could not factorise (not reachable with positive definite data terms) fall back
    to `_laplace_cov` (projected by `project_covariance`)."""
    p = prob.p
    x = np.empty((p, NJ, 3))
    cost = np.empty(p)
    iters = np.empty(p, dtype=np.int64)
    conv = np.empty(p, dtype=bool)
    r = 3 * NJ if cov_map is None else cov_map.shape[1]
    cov = np.empty((p, r, r))
    cov_ok = np.empty(p, dtype=bool)
    S = _S
    _kernel.newton_batch(
        np.ascontiguousarray(2.0 * prob.A), np.ascontiguousarray(prob.m.reshape(p, NJ, 3)),
        np.ascontiguousarray(prob.k, dtype=float), np.ascontiguousarray(prob.l), np.ascontiguousarray(prob.w2),
        np.ascontiguousarray(init, dtype=float), int(max_iter), float(tol), _IA64, _IB64,
        S["joint_at"], S["comp_ptr"], S["col_ptr"], S["ent_row"], S["upd_ptr"], S["upd_a"], S["upd_b"],
        S["upd_t"], S["bone_ent"], _NO_MAP if cov_map is None else cov_map, cov_map is not None,
        x, cost, iters, conv, cov, cov_ok,
    )
    if not cov_ok.all():
        bad = np.flatnonzero(~cov_ok)
        full = _laplace_cov(prob.select(bad), x[bad].reshape(bad.size, -1),
                            np.zeros((bad.size, 3 * NJ, 3 * NJ)), np.zeros(bad.size, bool))
        cov[bad] = full if cov_map is None else project_covariance(cov_map[bad], full)
    return PoseRefinement(joints=x, valid=prob.observed.copy(), cost=cost, iterations=iters, converged=conv,
                          covariance=cov)


# The bones never join the face (joints 0-4) to the body (5-16): the Hessian is block
# diagonal with a (15, 15) and a (36, 36) block, inverted separately.
_FACE = 15  # 3 x 5 face joints
# added to the Hessian's diagonal before the Laplace inverse (cost units per m^2, negligible beside
# any data or bone term): keeps a block that is positive definite only to rounding invertible
_LAPLACE_JITTER = 1e-12
if any((a < 5) != (b < 5) for a, b in BONES):
    raise ImportError("edge_node.pose.mle assumes that no bone joins the face (joints 0-4) to the body")


def _laplace_cov(prob: _Problem, x: np.ndarray, H: np.ndarray, h_exact: np.ndarray) -> np.ndarray:
    """Laplace covariance (H / 2)^-1 (P, 51, 51) at the solution x (P, 51): the exact Hessian
    there if it is positive definite (a minimum), else the guarded one (person by person).
    H (P, 51, 51) is the solver's last Hessian at x, exact where h_exact (P,); the others are
    re-evaluated exactly.
    The face and body blocks are Cholesky-tested and inverted separately, batched over people
    (numpy; note: LAPACK solves with many right-hand sides, e.g. dposv against the identity,
    start OpenBLAS worker threads that then spin on the other core)."""
    p = x.shape[0]
    Hh = 0.5 * H
    if not h_exact.all():
        redo = np.flatnonzero(~h_exact)
        Hh[redo] = 0.5 * prob.select(redo).derivatives(x[redo], True)[2]
    Hh.reshape(p, -1)[:, _FLAT_DIAG] += _LAPLACE_JITTER
    cov = np.zeros_like(Hh)
    guarded = {}
    for sl in (slice(0, _FACE), slice(_FACE, 3 * NJ)):
        blk = Hh[:, sl, sl]
        try:
            np.linalg.cholesky(blk)
        except np.linalg.LinAlgError:
            blk = blk.copy()
            for i in range(p):
                try:
                    np.linalg.cholesky(blk[i])
                except np.linalg.LinAlgError:  # not a minimum of the exact cost: the guarded Hessian
                    if i not in guarded:
                        guarded[i] = 0.5 * prob.select(np.array([i])).derivatives(x[i : i + 1], False)[2][0]
                    blk[i] = guarded[i][sl, sl] + _LAPLACE_JITTER * np.eye(blk.shape[-1])
        cov[:, sl, sl] = np.linalg.inv(blk)
    return cov


def eq7_cost(
    joints, view_mean, view_cov, view_valid, view_person, n_persons, lidar_mean, lidar_cov, lidar_valid,
    bone_lengths, bone_sigma, init, unobserved_sigma: float = 0.5,
) -> np.ndarray:
    """The cost (P,) that `refine_poses` minimises, at joints (P, 17, 3) (for tests and benches)."""
    p = int(n_persons)
    q = quadratic_data(view_mean, view_cov, view_valid, view_person, p, lidar_mean, lidar_cov, lidar_valid)
    prob = _Problem(q, bone_lengths, bone_sigma, np.asarray(init, dtype=float), unobserved_sigma)
    return prob.cost(np.asarray(joints, dtype=float).reshape(p, 3 * NJ))


def least_squares_residuals(prob_args: dict):
    """Residual and Jacobian functions of the same eq.-7 problem for one person, for
    scipy.optimize.least_squares (the benchmark / test reference).

    prob_args: keyword arguments of `refine_poses` for exactly one person. Returns
    (fun(x (51,)) -> r, jac(x) -> J, x0 (51,), const) with cost = |r|^2 + const.
    """
    a = dict(prob_args)
    p = int(a["n_persons"])
    if p != 1:
        raise ValueError(f"least_squares_residuals handles one person, got n_persons={p}")
    q = quadratic_data(a["view_mean"], a["view_cov"], a["view_valid"], a["view_person"], 1,
                       a.get("lidar_mean"), a.get("lidar_cov"), a.get("lidar_valid"))
    init = np.asarray(a["init"], dtype=float)
    prob = _Problem(q, a["bone_lengths"], a["bone_sigma"], init, a.get("unobserved_sigma", 0.5))
    # sum_j (x_j - m_j)^T A_j (x_j - m_j) + k = |L^T (x - m)|^2 + k, A = L L^T (block diagonal)
    LT = np.linalg.cholesky(prob.Ad[0]).T
    m = prob.m[0]
    const = float(prob.k[0])
    l, sw = prob.l[0], np.sqrt(prob.w[0])

    def fun(x):
        xj = x.reshape(NJ, 3)
        d = xj[_IA] - xj[_IB]
        n = np.linalg.norm(d, axis=1)
        return np.concatenate([LT @ (x - m), sw * (n - l)])

    def jac(x):
        xj = x.reshape(NJ, 3)
        d = xj[_IA] - xj[_IB]
        n = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        u = d / n[:, None]
        Jb = np.zeros((NB, NJ, 3))
        Jb[np.arange(NB), _IA] = sw[:, None] * u
        Jb[np.arange(NB), _IB] = -sw[:, None] * u
        return np.vstack([LT, Jb.reshape(NB, 3 * NJ)])

    return fun, jac, init.reshape(-1).copy(), const


# ----------------------------------------------------------------------------------------------
# Start strategy
# ----------------------------------------------------------------------------------------------

_CENTER_JOINTS = np.array([L_SHOULDER, R_SHOULDER, L_HIP, R_HIP, L_KNEE, R_KNEE, L_ANKLE, R_ANKLE])
_CENTER_JOINTS64 = _CENTER_JOINTS.astype(np.int64)
_HEAD_SHOULDER = np.array([NOSE, L_EYE, R_EYE, L_EAR, R_EAR, L_SHOULDER, R_SHOULDER])
# the column start slides a joint along its (unit) ray by at most this far (m): a wrong centre
# (a merged or missed view) moves the joints a bounded distance, not to the horizon
_MAX_COLUMN_SLIDE = 3.0
_RAY_XY_GUARD = 1e-6  # |d_xy|^2 floor of a near-vertical ray (a camera looking straight down)
# statures estimated from head and shoulder heights are clipped to this range (m): beyond the
# simulated bodies' range (`sim.skeleton.sample_bodies`, 1.45-2.05 m) a height is a detection error
_STATURE_RANGE_M = (1.4, 2.1)


def ray_axis(cov: np.ndarray) -> np.ndarray:
    """Unit dominant eigenvector (..., 3) of covariances (..., 3, 3) (the viewing ray of a
    back-projected Gaussian), by 3 power iterations from -z; sign: pointing down
    (`mle_kernel.ray_axis_batch`)."""
    cov = np.asarray(cov, dtype=float)
    return _kernel.ray_axis_batch(np.ascontiguousarray(cov.reshape(-1, 3, 3))).reshape(cov.shape[:-1])


def column_points(view_mean, view_cov, view_valid, center) -> np.ndarray:
    """Slide each view mean (V, 17, 3) along its ray to the point horizontally closest to the
    vertical line through its person's centre (V, 2):  x = mu + tau d,
    tau = -((mu_xy - c) . d_xy) / |d_xy|^2.  Invalid joints are left as they are."""
    d = ray_axis(view_cov)
    dxy = d[..., :2]
    den = np.maximum(np.einsum("vjk,vjk->vj", dxy, dxy), _RAY_XY_GUARD)
    tau = -np.einsum("vjk,vjk->vj", view_mean[..., :2] - center[:, None, :], dxy) / den
    tau = np.clip(tau, -_MAX_COLUMN_SLIDE, _MAX_COLUMN_SLIDE)
    out = view_mean + tau[..., None] * d
    return np.where(view_valid[..., None], out, view_mean)


def stature_from_points(points: np.ndarray, valid: np.ndarray, prior: float) -> tuple[np.ndarray, np.ndarray]:
    """Stature (N,) from joint heights of head and shoulder joints: median z_j / ratio_j;
    (prior, False) where none is valid. points (N, 17, 3), valid (N, 17) -> (stature, estimated)."""
    ratio = (HEIGHT_RATIO + GAIT_HEIGHT_SHIFT)[_HEAD_SHOULDER]
    z = points[:, _HEAD_SHOULDER, 2] / ratio
    ok = valid[:, _HEAD_SHOULDER]
    cnt = ok.sum(axis=1)
    zs = np.sort(np.where(ok, z, np.inf), axis=1)  # valid values first
    lo = np.take_along_axis(zs, np.maximum((cnt - 1) // 2, 0)[:, None], 1)[:, 0]
    hi = np.take_along_axis(zs, np.maximum(cnt // 2, 0)[:, None], 1)[:, 0]
    est = cnt > 0
    med = np.where(est, 0.5 * (np.where(est, lo, 0.0) + np.where(est, hi, 0.0)), prior)
    return np.where(est, np.clip(med, *_STATURE_RANGE_M), prior), est


def person_centers(q: QuadraticData) -> np.ndarray:
    """Horizontal centre (P, 2) of each person from the fused joint means of torso and legs,
    weighted by their horizontal information (trace of the xy block); any observed joint if
    none of those is (`mle_kernel.person_centers_batch`)."""
    return _kernel.person_centers_batch(np.ascontiguousarray(q.A, dtype=float), np.ascontiguousarray(q.b, dtype=float),
                                        np.ascontiguousarray(q.observed), _CENTER_JOINTS64)


# (children, parents, bone index of each (child, parent)) processed in order: torso widths and
# face first, then limbs outwards
_LIMB_STEPS = tuple(
    (c, pa, np.array([next(k for k, (a, b) in enumerate(BONES) if {a, b} == {ci, pi}) for ci, pi in zip(c, pa)]))
    for c, pa in (
        (np.array([6, 12, 1, 2]), np.array([5, 11, 0, 0])),
        (np.array([7, 8, 13, 14, 3, 4]), np.array([5, 6, 11, 12, 1, 2])),
        (np.array([9, 10, 15, 16]), np.array([7, 8, 13, 14])),
    )
)


def initial_pose(
    view_mean,
    view_cov,
    view_valid,
    view_person,
    n_persons,
    lidar_mean=None,
    lidar_cov=None,
    lidar_valid=None,
    *,
    stature=None,
    stature_prior: float = 1.70,
    bone_sigma_frac: float = 0.05,
    bone_sigma_min: float = 0.015,
    n_yaw: int = 8,
) -> np.ndarray:
    """Start (P, 17, 3) for `refine_poses`: the best of n_yaw x 3 body-shape candidates.

    1. the person's centre c from the information-fused torso and leg joints (views + LiDAR),
       its stature given or estimated from the head and shoulders of the column start;
    2. for each candidate (yaw psi_k, body shape g in standing / two mid-strides of
       `stride_templates`) every joint has a horizontal target c + H Rot(psi_k) T_g,j; every
       view's joint mean slides along its ray (the dominant axis of its covariance) to the
       point horizontally closest to that target, averaged over the views that saw the joint;
       joints no view saw take the template point;
    3. the candidate with the lowest eq.-7 cost (data + bone terms; bone lengths from the
       stature) is returned. The ray parameterisation keeps every start on the observed rays,
       the candidates choose the depth ordering (front/back, which leg is forward) that the
       local solver cannot change.

    Steps 2-3 run compiled (`start_kernel.best_candidates`, one candidate at a time).
    """
    p = int(n_persons)
    view_mean = np.asarray(view_mean, dtype=float)
    view_cov = np.asarray(view_cov, dtype=float)
    view_valid = np.asarray(view_valid, dtype=bool)
    view_person = np.asarray(view_person).astype(np.int64)
    q = quadratic_data(view_mean, view_cov, view_valid, view_person, p, lidar_mean, lidar_cov, lidar_valid)
    if p == 0:
        return np.zeros((0, NJ, 3))
    cen = person_centers(q)
    wsum, st = _start_stature(view_mean, view_cov, view_valid, view_person, cen, stature, stature_prior)
    obs = q.observed
    m, Ainv = _fused_means(q)
    bl = st[:, None] * BONE_RATIO[None]
    w = 1.0 / np.maximum(bone_sigma_frac * bl, bone_sigma_min) ** 2  # (P, B)
    lv = np.zeros((p, NJ), bool) if lidar_mean is None else np.asarray(lidar_valid, dtype=bool) & ~(wsum > 0)
    lm = np.zeros((p, NJ, 3)) if lidar_mean is None else np.asarray(lidar_mean, dtype=float)
    d = ray_axis(view_cov) if view_mean.shape[0] else np.zeros((0, NJ, 3))  # (V, 17, 3)
    args = (cen, st, view_mean, d, view_valid, view_person, wsum, lm, lv, m, ray_axis(Ainv), obs, q.A, w, n_yaw)
    return _best_candidate_compiled(*args)


def _start_stature(view_mean, view_cov, view_valid, view_person, cen, stature, stature_prior):
    """Step 1 of `initial_pose`: the valid views per joint wsum (P, 17) and the statures (P,), given
    or estimated from the head and shoulders of the views' column start at the centres cen (P, 2)."""
    p, v = cen.shape[0], view_mean.shape[0]
    onehot = np.zeros((p, v))
    onehot[view_person, np.arange(v)] = 1.0
    wv = view_valid.astype(float)
    wsum = onehot @ wv  # (P, 17)
    if stature is not None:
        return wsum, np.broadcast_to(np.asarray(stature, dtype=float), (p,)).astype(float)
    col = column_points(view_mean, view_cov, view_valid, cen[view_person]) if v else view_mean
    pts = np.einsum("pv,vjk->pjk", onehot, col * wv[..., None]) / np.maximum(wsum, 1e-300)[..., None]
    st, _ = stature_from_points(pts, wsum > 0, stature_prior)
    return wsum, st


def _fused_means(q: QuadraticData) -> tuple[np.ndarray, np.ndarray]:
    """The information-fused joint means m = A^-1 b (P, 17, 3) and A^-1 (P, 17, 3, 3) (identity
    where a joint is unobserved, m there 0)."""
    obs = q.observed
    Ainv = _inv3(np.where(obs[..., None, None], q.A, _EYE3))
    return np.matmul(Ainv, np.where(obs[..., None], q.b, 0.0)[..., None])[..., 0], Ainv


_TEMPLATES = np.ascontiguousarray(stride_templates())  # start body shapes (G, 17, 3), units of stature
_STEPS_CHILD = np.concatenate([c for c, _, _ in _LIMB_STEPS]).astype(np.int64)
_STEPS_PARENT = np.concatenate([pa for _, pa, _ in _LIMB_STEPS]).astype(np.int64)
_STEPS_BONE = np.concatenate([b for _, _, b in _LIMB_STEPS]).astype(np.int64)
_STEPS_PTR = np.cumsum([0] + [c.size for c, _, _ in _LIMB_STEPS]).astype(np.int64)


def _yaws(n_yaw: int) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin of the candidate yaws psi_k = 2 pi k / n_yaw (Y,)."""
    psi = np.arange(n_yaw) * (2 * np.pi / n_yaw)
    return np.cos(psi), np.sin(psi)


def _best_candidate_compiled(cen, st, view_mean, d, view_valid, view_person, wsum, lm, lv, m, axis, obs, A, w,
                             n_yaw) -> np.ndarray:
    """Steps 2-3 of `initial_pose` in compiled code (`start_kernel.best_candidates`): cen (P, 2), st (P,),
    view_* (V, ...), d (V, 17, 3) ray axes, wsum (P, 17) valid views per joint, lm / lv (P, 17, 3) /
    (P, 17) LiDAR means used where no view saw the joint, m / axis (P, 17, 3) fused means and ray
    axes, obs (P, 17), A (P, 17, 3, 3), w (P, B) bone weights -> start (P, 17, 3)."""
    cs, sn = _yaws(n_yaw)
    c = np.ascontiguousarray
    return _start_kernel.best_candidates(
        c(cen, dtype=float), c(st, dtype=float), _TEMPLATES, cs, sn, c(view_mean), c(d), c(view_valid),
        c(view_person), c(wsum, dtype=float), c(lm), c(lv), c(m), c(axis), c(obs), c(A), BONE_RATIO, _IA64, _IB64,
        c(w), _STEPS_CHILD, _STEPS_PARENT, _STEPS_BONE, _STEPS_PTR)
