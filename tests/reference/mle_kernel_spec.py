"""Numpy specification of `edge_node.pose.mle_kernel`: the damped Newton of eq. 7 (`newton_batch`),
the data terms (`quadratic_sums`, `centred_form`), the start's helpers (`person_centers_batch`,
`ray_axis_batch`) and the 3x3 inverse (`inv3_batch`, `adjugate3`).

The dense batched form of the algorithm the kernel runs block-sparse, person by person (same
damping, gain ratio, exact / guarded Hessian switch, stopping rules, Laplace covariance): the
Hessian (P, 51, 51) written by `mle._Problem.derivatives` with one np.put of its non-zero blocks,
one LAPACK dposv per person per iteration, people that stop leave the batch. Test-only: no
production module imports this (tests/test_kernel_specs.py holds the kernels to it).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dposv as _dposv

from edge_node.pose import mle
from edge_node.pose.mle import (
    _CENTER_JOINTS,
    _EYE3,
    _FLAT_DIAG,
    NJ,
    PoseRefinement,
    QuadraticData,
    _laplace_cov,
    _Problem,
    project_covariance,
)


def refine_poses(view_mean, view_cov, view_valid, view_person, n_persons, lidar_mean, lidar_cov, lidar_valid,
                 bone_lengths, bone_sigma, init, *, max_iter: int = 50, tol: float = 1e-9,
                 unobserved_sigma: float = 0.5, lidar_person=None, cov_map=None) -> PoseRefinement:
    """`mle.refine_poses` (same arguments, same checks of the data) solved by `newton`."""
    p = int(n_persons)
    init = np.asarray(init, dtype=float)
    q = mle.quadratic_data(view_mean, view_cov, view_valid, view_person, p, lidar_mean, lidar_cov, lidar_valid,
                           lidar_person)
    prob = _Problem(q, bone_lengths, bone_sigma, init, unobserved_sigma)
    G = None if cov_map is None else np.asarray(cov_map, dtype=float)
    return newton(prob, init.reshape(p, 3 * NJ).copy(), max_iter, tol, G)


def newton(prob: _Problem, x: np.ndarray, max_iter: int, tol: float,
           cov_map: np.ndarray | None = None) -> PoseRefinement:
    """Damped Newton batched over people (the specification of `mle_kernel.newton_batch`).
    x (P, 51) start; cov_map (P, r, 51) or None: the full Laplace covariance, then projected
    by `project_covariance` (see `refine_poses`).

    Levenberg-Marquardt damping lambda diag(H), Nielsen's update of lambda from the gain
    ratio rho = actual / predicted decrease. Far from the minimum the Hessian is the
    PD-guarded one (compressed bones' negative curvature clipped); once a step gains less
    than 1 % of the cost the exact Hessian is used (near a minimum it is positive definite
    and restores quadratic convergence; where its Cholesky fails, the guarded one is taken
    for that step). Costs and derivatives are evaluated for the people still iterating
    at once (one vectorised call per iteration); a person that stops (converged or given
    up) leaves the batch, so an iteration's cost follows the number of active people.
    The 51x51 Cholesky solves (LAPACK dposv) and the scalar step control run per active
    person (each person's iterates do not depend on the others: batched == one by one).

    The predicted decrease of the step delta solving (H + lambda D) delta = -g, D = diag(H):
        pred = -(g.delta + delta^T H delta / 2) = (-g.delta + lambda delta^T D delta) / 2.
    """
    p = prob.p
    out_x = x.copy()
    out_cost = np.zeros(p)
    out_iters = np.zeros(p, dtype=np.int64)
    out_conv = np.zeros(p, dtype=bool)
    out_H = np.zeros((p, 3 * NJ, 3 * NJ))
    out_hex = np.zeros(p, dtype=bool)  # out_H is the exact Hessian at out_x
    # state of the active people, row k of x / g / H is person idx[k]
    idx = list(range(p))
    lam = [0.05] * p
    nu = [2.0] * p
    iters = [0] * p
    exact = [False] * p
    h_exact = [False] * p  # H[k] was evaluated with the exact Hessian
    sub = prob
    x = x.copy()
    cost_a, g, H = sub.derivatives(x, False)
    cost = cost_a.tolist()

    def retire(stop: list[bool], conv: list[bool]):
        """Write the people with stop[k] to the output, return the remaining state."""
        nonlocal idx, lam, nu, iters, exact, h_exact, cost, sub, x, g, H
        gone = [k for k in range(len(idx)) if stop[k]]
        keep = [k for k in range(len(idx)) if not stop[k]]
        gi = [idx[k] for k in gone]
        out_x[gi], out_H[gi] = x[gone], H[gone]
        for k, i in zip(gone, gi):
            out_cost[i], out_iters[i], out_conv[i], out_hex[i] = cost[k], iters[k], conv[k], h_exact[k]
        if keep:
            ka = np.array(keep)
            sub = sub.select(ka)
            x, g, H = x[ka], g[ka], H[ka]
        idx, lam, nu, iters, exact, h_exact, cost = (
            [s_[k] for k in keep] for s_ in (idx, lam, nu, iters, exact, h_exact, cost))
        return keep

    for _ in range(max_iter):
        na = len(idx)
        if not na:
            break
        # damped systems (H + lambda diag(H)) delta = -g, one LAPACK Cholesky solve per person
        lam_a = np.array(lam)
        Hd = H.copy()
        Hdiag = H.reshape(na, -1)[:, _FLAT_DIAG]
        Hd.reshape(na, -1)[:, _FLAT_DIAG] *= (1.0 + lam_a)[:, None]
        mg = -g
        delta = np.empty_like(x)
        okl = [True] * na
        for k in range(na):
            _, d, info = _dposv(Hd[k], mg[k], lower=1, overwrite_a=1, overwrite_b=0)
            if info and exact[k]:  # exact Hessian not PD here: the guarded one for this step
                Hk = sub.select(np.array([k])).derivatives(x[k : k + 1], False)[2][0]
                if Hdiag.base is not None:
                    Hdiag = Hdiag.copy()
                Hdiag[k] = Hk.flat[_FLAT_DIAG]
                Hk.flat[_FLAT_DIAG] *= 1.0 + lam[k]
                _, d, info = _dposv(Hk, mg[k], lower=1)
            if info:  # not reachable with PD data terms: no step, damp harder
                okl[k] = False
                d = 0.0
            delta[k] = d
            iters[k] += 1
        pred = (0.5 * (lam_a * np.vecdot(Hdiag * delta, delta) + np.vecdot(mg, delta))).tolist()
        # converged: the model predicts a gain <= tol x cost (the step is not worth an evaluation)
        small = [okl[k] and pred[k] <= tol * max(abs(cost[k]), 1e-12) for k in range(na)]
        if any(small):
            keep = retire(small, small)
            if not keep:
                break
            delta, pred = delta[np.array(keep)], [pred[k] for k in keep]
            na = len(keep)
        ex = all(exact) or (np.array(exact) if any(exact) else False)
        c_new, g_new, H_new = sub.derivatives(x + delta, ex)
        c_list = c_new.tolist()
        ev_exact = list(exact)
        acc, stop, conv = [], [], []
        for k in range(na):
            gain = cost[k] - c_list[k]
            scale = max(abs(cost[k]), 1e-12)
            done = c = False
            if gain > 0:
                rho = gain / max(pred[k], 1e-300)
                lam[k] *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu[k] = 2.0
                acc.append(k)
                cost[k] = c_list[k]
                h_exact[k] = ev_exact[k]
                if gain <= tol * scale:
                    done = c = True
                elif gain < 0.01 * scale:
                    exact[k] = True  # near the minimum: the exact Hessian from the next evaluation on
            else:
                lam[k] *= nu[k]
                nu[k] *= 2.0
                if pred[k] <= tol * scale or lam[k] > 1e12:
                    done, c = True, pred[k] <= tol * scale
            stop.append(done)
            conv.append(c)
        if len(acc) == na:
            x += delta
            g, H = g_new, H_new
        elif acc:
            a_ = np.array(acc)
            x[a_] += delta[a_]
            g[a_], H[a_] = g_new[a_], H_new[a_]
        if any(stop):
            retire(stop, conv)
    if idx:  # max_iter reached
        out_x[idx], out_H[idx] = x, H
        for k, i in enumerate(idx):
            out_cost[i], out_iters[i], out_hex[i] = cost[k], iters[k], h_exact[k]
    cov = _laplace_cov(prob, out_x, out_H, out_hex)
    return PoseRefinement(
        joints=out_x.reshape(p, NJ, 3),
        valid=prob.observed.copy(),
        cost=out_cost,
        iterations=out_iters,
        converged=out_conv,
        covariance=cov if cov_map is None else project_covariance(cov_map, cov),
    )


def _inv3(m: np.ndarray) -> np.ndarray:
    """`inv3_batch` of matrices (..., 3, 3)."""
    return inv3_batch(m.reshape(-1, 3, 3)).reshape(m.shape)


def person_centers(q: QuadraticData) -> np.ndarray:
    """Specification of `mle_kernel.person_centers_batch` (`mle.person_centers`): the horizontal centre
    (P, 2) of each person, the torso and leg joints' fused means weighted by their horizontal
    information tr(A_xy); any observed joint if none of those is; (0, 0) if nothing is."""
    A = q.A[:, _CENTER_JOINTS]
    ok = q.observed[:, _CENTER_JOINTS]
    Ai = np.where(ok[..., None, None], A, _EYE3)
    m = np.matmul(_inv3(Ai), np.where(ok[..., None], q.b[:, _CENTER_JOINTS], 0.0)[..., None])[..., 0]
    wgt = np.where(ok, A[..., 0, 0] + A[..., 1, 1], 0.0)
    wsum = wgt.sum(axis=1)
    cen = np.einsum("pj,pjk->pk", wgt, m[..., :2]) / np.maximum(wsum, 1e-300)[:, None]
    # fall back to any observed joint
    anyw = np.where(q.observed, q.A[..., 0, 0] + q.A[..., 1, 1], 0.0)
    Aall = np.where(q.observed[..., None, None], q.A, _EYE3)
    mall = np.matmul(_inv3(Aall), np.where(q.observed[..., None], q.b, 0.0)[..., None])[..., 0]
    cen2 = np.einsum("pj,pjk->pk", anyw, mall[..., :2]) / np.maximum(anyw.sum(1), 1e-300)[:, None]
    return np.where((wsum > 0)[:, None], cen, cen2)


# ------------------------------------------------------------- the data terms and the start's helpers
def adjugate(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(adj(S) (..., 3, 3), det S (...)) of 3x3 matrices S (..., 3, 3): adj_ij the (j, i) cofactor,
    det S = S_00 adj_00 + S_01 adj_10 + S_02 adj_20 (`mle_kernel.adjugate3`)."""
    a = S
    W = np.empty_like(a)
    W[..., 0, 0] = a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1]
    W[..., 0, 1] = a[..., 0, 2] * a[..., 2, 1] - a[..., 0, 1] * a[..., 2, 2]
    W[..., 0, 2] = a[..., 0, 1] * a[..., 1, 2] - a[..., 0, 2] * a[..., 1, 1]
    W[..., 1, 0] = a[..., 1, 2] * a[..., 2, 0] - a[..., 1, 0] * a[..., 2, 2]
    W[..., 1, 1] = a[..., 0, 0] * a[..., 2, 2] - a[..., 0, 2] * a[..., 2, 0]
    W[..., 1, 2] = a[..., 0, 2] * a[..., 1, 0] - a[..., 0, 0] * a[..., 1, 2]
    W[..., 2, 0] = a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]
    W[..., 2, 1] = a[..., 0, 1] * a[..., 2, 0] - a[..., 0, 0] * a[..., 2, 1]
    W[..., 2, 2] = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    det = a[..., 0, 0] * W[..., 0, 0] + a[..., 0, 1] * W[..., 1, 0] + a[..., 0, 2] * W[..., 2, 0]
    return W, det


def inv3_batch(m: np.ndarray) -> np.ndarray:
    """m^-1 = adj(m) / det m (N, 3, 3); inf / NaN where m is singular (`mle_kernel.inv3_batch`)."""
    W, det = adjugate(m)
    with np.errstate(divide="ignore", invalid="ignore"):
        return W / det[:, None, None]


def ray_axis_batch(cov: np.ndarray) -> np.ndarray:
    """Dominant eigenvector (N, 3) of cov (N, 3, 3) by 3 power iterations from v = -e_z,
    v <- C v / max(|C v|, 1e-300), then the sign with v_z <= 0 (`mle_kernel.ray_axis_batch`)."""
    v = np.broadcast_to(np.array([0.0, 0.0, -1.0]), (cov.shape[0], 3))
    for _ in range(3):
        w = np.einsum("nij,nj->ni", cov, v)
        v = w / np.maximum(np.sqrt(np.sum(w * w, axis=1)), 1e-300)[:, None]
    return np.where(v[:, 2:3] > 0, -v, v)


def quadratic_sums(view_mean, view_cov, view_valid, view_person, n_persons, lidar_mean, lidar_cov, lidar_valid,
                   lidar_person):
    """A (P, 17, 3, 3) = sum Sigma^-1, b (P, 17, 3) = sum Sigma^-1 mu, c (P,) = sum mu^T Sigma^-1 mu,
    observed (P, 17) over the views (V, 17, ...) of person view_person and the LiDAR sets (L, 17, ...)
    of person lidar_person (`mle_kernel.quadratic_sums`). Sigma^-1 = adj(S) / det S of
    S = (Sigma + Sigma^T) / 2; a joint counts only if valid, det S != 0 and finite, the inverse
    finite with a positive trace; observed where some counted inverse has W_00 > 0."""
    mean = np.concatenate([view_mean, lidar_mean])
    cov = np.concatenate([view_cov, lidar_cov])
    valid = np.concatenate([view_valid, lidar_valid])
    person = np.concatenate([view_person, lidar_person]).astype(np.int64)
    S = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        W, det = adjugate(S)
        W = W / det[..., None, None]
    use = valid & (det != 0.0) & np.isfinite(det)
    use &= np.all(np.isfinite(W), axis=(-1, -2)) & (np.trace(W, axis1=-2, axis2=-1) > 0.0)
    W = np.where(use[..., None, None], W, 0.0)
    Wm = np.einsum("njab,njb->nja", W, np.where(use[..., None], mean, 0.0))
    p, nj = int(n_persons), mean.shape[1]
    A, b, c = np.zeros((p, nj, 3, 3)), np.zeros((p, nj, 3)), np.zeros(p)
    observed = np.zeros((p, nj), bool)
    np.add.at(A, person, W)
    np.add.at(b, person, Wm)
    np.add.at(c, person, np.einsum("nja,nja->n", Wm, np.where(use[..., None], mean, 0.0)))
    np.logical_or.at(observed, person, use & (W[..., 0, 0] > 0.0))
    return A, b, c, observed


def centred_form(A, b, c, observed, init, w_unobserved):
    """The data terms in centred form sum_j (x_j - m_j)^T A'_j (x_j - m_j) + k, with the weak prior
    w_u |x_j - x0_j|^2 on the unobserved joints: A'_j = A_j + w_u I, b'_j = b_j + w_u x0_j,
    c' = c + w_u sum |x0_j|^2 (unobserved j), m_j = A'_j^-1 b'_j, k = c' - sum_j b'_j^T m_j
    (`mle_kernel.centred_form`) -> A' (P, 17, 3, 3), m (P, 17, 3), k (P,)."""
    un = ~observed
    A1 = A + np.where(un[..., None, None], w_unobserved * np.eye(3), 0.0)
    b1 = b + np.where(un[..., None], w_unobserved * init, 0.0)
    k = c + np.sum(np.where(un, w_unobserved * np.sum(init * init, axis=-1), 0.0), axis=1)
    m = np.linalg.solve(A1, b1[..., None])[..., 0]
    return A1, m, k - np.einsum("pja,pja->p", b1, m)


# ------------------------------------------------------------- one person's derivatives and damped solve
def derivatives(prob: _Problem, x: np.ndarray, exact: bool):
    """(cost, grad (51,), Hessian (51, 51)) of eq. 7 for one person at x (51,)
    (`mle_kernel.derivatives`; the dense form `mle._Problem.derivatives`: exact, or the compressed
    bones' negative transverse curvature clipped to 0)."""
    c, g, H = prob.derivatives(np.asarray(x, float).reshape(1, -1), exact)
    return float(c[0]), g[0], H[0]


def damped_solve(H: np.ndarray, lam: float, b: np.ndarray):
    """(positive definite, delta (51,) or None) of (H + lam diag(H)) delta = b (`mle_kernel.factor`
    and `solve`): the Cholesky test of the damped matrix, then its solve."""
    Hd = H + lam * np.diag(np.diag(H))
    try:
        L = np.linalg.cholesky(Hd)
    except np.linalg.LinAlgError:
        return False, None
    return True, np.linalg.solve(L.T, np.linalg.solve(L, b))
