"""Compiled (numba) damped-Newton kernel of the pose MLE (paper eq. 7), block-sparse.

The same algorithm as its numpy specification (tests/reference/mle_kernel_spec.py: same damping, gain ratio,
exact / guarded Hessian switch, stopping rules, Laplace covariance), person by person in
compiled code. What makes it fast is the structure of the Hessian: per-joint 3x3 blocks on
the diagonal and one 3x3 block per bone off it,

    H = blockdiag(2 A_j + sum_{bones b at j} M_b)  -  sum_b M_b on the blocks (a_b, b_b), (b_b, a_b),
    M_b = 2 w_b [(1 - t_b) u_b u_b^T + t_b I],  t_b = r_b / |d_b| (exact) or max(r_b, 0) / |d_b| (guarded).

The bone graph is two trees (face) plus limb chains hanging off the torso cycle (body), so a
block Cholesky H = L L^T in a minimum-degree elimination order (leaves first: wrists, ankles,
ears, then elbows, knees, eyes, then the torso) creates fill only inside the torso: ~20
off-diagonal 3x3 blocks instead of a dense 51x51 factor (~2 kflop instead of ~22 kflop).
The order is derived from `BONES` at import (`elimination_structure`), not hard-coded.

Numba, not numpy: the solver does ~10-30 iterations of small 3x3 block operations per
person; numpy would spend ~3 us of call overhead per operation (the reference is bound by
that), compiled code does a whole iteration in a few microseconds. The kernel is compiled
eagerly with explicit signatures and cached on disk (`cache=True`), so importing this
module is the warm-up: a process pays compilation once per installation, then a cache load.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# ----------------------------------------------------------------------------------------------
# Symbolic factorisation (pure Python, at import)
# ----------------------------------------------------------------------------------------------


def elimination_structure(bones, n_joints: int) -> dict[str, np.ndarray]:
    """Elimination order and the block structure of the Cholesky factor of eq. 7's Hessian.

    Joints are grouped by connected component of the bone graph (components contiguous in
    the order, so each can be factorised on its own); within a component, minimum degree
    (ties: lowest joint index). Eliminating a joint connects its remaining neighbours (fill).

    Returns int64 arrays (positions are indices into the elimination order):
      joint_at (n,) joint at each position, pos_of (n,) position of each joint,
      comp_ptr (C + 1,) position ranges of the components,
      col_ptr (n + 1,), ent_row (E,): off-diagonal factor blocks of column c are the entries
        col_ptr[c]..col_ptr[c+1]-1, block (ent_row[e], c), ent_row[e] > c,
      upd_ptr (n + 1,), upd_a, upd_b, upd_t (U,): after column c, for u in its range,
        block (row a, row b) -= L_a L_b^T, target entry upd_t (-1: the diagonal block of row a),
      bone_ent (B,): the entry holding bone b's off-diagonal block.
    """
    adj = [set() for _ in range(n_joints)]
    for a, b in bones:
        adj[a].add(b)
        adj[b].add(a)
    order, comp_ptr, g = _elimination_order(adj)
    pos_of = np.empty(n_joints, np.int64)
    pos_of[np.array(order)] = np.arange(n_joints)
    # filled graph in positions: the later neighbours of each position
    later = [sorted(int(pos_of[k]) for k in g[order[c]] if pos_of[k] > c) for c in range(n_joints)]
    col_ptr, ent_row, ent_of = [0], [], {}
    for c in range(n_joints):
        for r in later[c]:
            ent_of[(r, c)] = len(ent_row)
            ent_row.append(r)
        col_ptr.append(len(ent_row))
    upd_ptr, upd_a, upd_b, upd_t = _update_lists(col_ptr, ent_row, ent_of)
    bone_ent = []
    for a, b in bones:
        pa, pb = int(pos_of[a]), int(pos_of[b])
        bone_ent.append(ent_of[(max(pa, pb), min(pa, pb))])
    i64 = lambda v: np.asarray(v, dtype=np.int64)  # noqa: E731
    return dict(joint_at=i64(order), pos_of=pos_of, comp_ptr=i64(comp_ptr), col_ptr=i64(col_ptr),
                ent_row=i64(ent_row), upd_ptr=i64(upd_ptr), upd_a=i64(upd_a), upd_b=i64(upd_b),
                upd_t=i64(upd_t), bone_ent=i64(bone_ent))


def _components(adj: list[set]) -> tuple[list[int], int]:
    """Connected components of the graph adj (n neighbour sets) -> (component of each node, count),
    numbered in order of their lowest node."""
    n = len(adj)
    comp = [-1] * n
    ncomp = 0
    for s in range(n):
        if comp[s] >= 0:
            continue
        stack = [s]
        comp[s] = ncomp
        while stack:
            j = stack.pop()
            for k in adj[j]:
                if comp[k] < 0:
                    comp[k] = ncomp
                    stack.append(k)
        ncomp += 1
    return comp, ncomp


def _elimination_order(adj: list[set]) -> tuple[list[int], list[int], list[set]]:
    """Minimum-degree elimination order (ties: lowest node) component by component -> (order (n,),
    component position ranges (C + 1,), the filled graph)."""
    comp, ncomp = _components(adj)
    order, comp_ptr = [], [0]
    g = [set(a) for a in adj]
    for c in range(ncomp):
        left = {j for j in range(len(adj)) if comp[j] == c}
        while left:
            j = min(left, key=lambda v: (len(g[v] & left), v))
            nb = g[j] & left
            for a in nb:  # fill: the remaining neighbours become a clique
                g[a] |= nb - {a}
            left.remove(j)
            order.append(j)
        comp_ptr.append(len(order))
    return order, comp_ptr, g


def _update_lists(col_ptr: list[int], ent_row: list[int], ent_of: dict) -> tuple[list, list, list, list]:
    """The rank-3 updates after each column (see `elimination_structure`): upd_ptr (n + 1,),
    upd_a, upd_b, upd_t (U,)."""
    upd_ptr, upd_a, upd_b, upd_t = [0], [], [], []
    for c in range(len(col_ptr) - 1):
        ents = list(range(col_ptr[c], col_ptr[c + 1]))
        for ea in ents:
            for eb in ents:
                ra, rb = ent_row[ea], ent_row[eb]
                if rb > ra:
                    continue
                upd_a.append(ea)
                upd_b.append(eb)
                upd_t.append(-1 if ea == eb else ent_of[(ra, rb)])
        upd_ptr.append(len(upd_a))
    return upd_ptr, upd_a, upd_b, upd_t


# ----------------------------------------------------------------------------------------------
# Compiled pieces
# ----------------------------------------------------------------------------------------------

_F8_1 = "float64[::1]"
_F8_2 = "float64[:, ::1]"
_F8_3 = "float64[:, :, ::1]"
_F8_4 = "float64[:, :, :, ::1]"
_I8_1 = "int64[::1]"


@njit(f"float64({_F8_2}, {_F8_3}, {_F8_2}, float64, {_F8_1}, {_F8_1}, {_I8_1}, {_I8_1}, boolean, "
      f"{_F8_3}, {_F8_3}, {_F8_2})", cache=True)
def derivatives(x, A2, m, k, l, w2, ia, ib, exact, D, M, g):  # pragma: no cover - compiled
    """Eq.-7 cost of one person at x (17, 3); fills the gradient g (17, 3), the Hessian's
    diagonal blocks D (17, 3, 3) and the bone blocks M (B, 3, 3) (H_ab = H_ba = -M_b).

    cost = (x - m)^T A (x - m) + k + sum_b w_b r_b^2,  r_b = |d_b| - l_b,  d_b = x_a - x_b,
    grad = 2 A (x - m) + sum_b 2 w_b r_b (+-u_b),      u_b = d_b / |d_b|,
    M_b  = 2 w_b [(1 - t_b) u_b u_b^T + t_b I],  t_b = r_b / |d_b| (exact) or max(r_b, 0) / |d_b|.
    A2 = 2 A (17, 3, 3), w2 = 2 w (B,).
    """
    nj = x.shape[0]
    data = 0.0
    for j in range(nj):
        e0, e1, e2 = x[j, 0] - m[j, 0], x[j, 1] - m[j, 1], x[j, 2] - m[j, 2]
        for r in range(3):
            gr = A2[j, r, 0] * e0 + A2[j, r, 1] * e1 + A2[j, r, 2] * e2
            g[j, r] = gr
            for c in range(3):
                D[j, r, c] = A2[j, r, c]
        data += g[j, 0] * e0 + g[j, 1] * e1 + g[j, 2] * e2
    bone = 0.0
    for b in range(ia.shape[0]):
        a, c_ = ia[b], ib[b]
        d0, d1, d2 = x[a, 0] - x[c_, 0], x[a, 1] - x[c_, 1], x[a, 2] - x[c_, 2]
        n = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + 1e-12
        r = n - l[b]
        wr = w2[b] * r
        bone += wr * r
        u0, u1, u2 = d0 / n, d1 / n, d2 / n
        g[a, 0] += wr * u0
        g[a, 1] += wr * u1
        g[a, 2] += wr * u2
        g[c_, 0] -= wr * u0
        g[c_, 1] -= wr * u1
        g[c_, 2] -= wr * u2
        t = r / n if exact else max(r, 0.0) / n
        wt = w2[b] * t
        cu = w2[b] - wt
        u = (u0, u1, u2)
        for i in range(3):
            for q in range(3):
                v = cu * u[i] * u[q]
                if i == q:
                    v += wt
                M[b, i, q] = v
                D[a, i, q] += v
                D[c_, i, q] += v
    return 0.5 * (data + bone) + k


@njit(cache=True)
def factor(D, M, alpha, lam, eps, c0, c1, joint_at, col_ptr, ent_row, upd_ptr, upd_a, upd_b, upd_t,
           bone_ent, Ld, Lo):  # pragma: no cover - compiled
    """Block Cholesky of S = alpha H + diag(alpha lam diag(H) + eps) on positions c0..c1-1
    (a whole component: no entry leaves it); H given by D (17, 3, 3) and M (B, 3, 3).
    Ld (17, 3, 3) diagonal factor blocks by position (lower triangular, with the reciprocals
    1 / l_ii stored on the diagonal), Lo (E, 3, 3) the off-diagonal ones. Right-looking: L_cc = chol(S_cc), L_ec = S_ec L_cc^-T,
    S_(a,b) -= L_a L_b^T. False if S is not positive definite (a pivot <= 0 or NaN).
    Scalar indexing only (no array views or temporaries in the loops)."""
    for c in range(c0, c1):
        j = joint_at[c]
        for r in range(3):
            for q in range(3):
                Ld[c, r, q] = alpha * D[j, r, q]
            Ld[c, r, r] = alpha * D[j, r, r] * (1.0 + lam) + eps
        for e in range(col_ptr[c], col_ptr[c + 1]):
            for r in range(3):
                for q in range(3):
                    Lo[e, r, q] = 0.0
    for b in range(bone_ent.shape[0]):
        e = bone_ent[b]
        if ent_row[e] >= c0 and ent_row[e] < c1:
            for r in range(3):
                for q in range(3):
                    Lo[e, r, q] = -alpha * M[b, r, q]
    for c in range(c0, c1):
        # 3x3 Cholesky of the (updated) diagonal block, in place
        a = Ld[c, 0, 0]
        if not a > 0.0:
            return False
        l00 = np.sqrt(a)
        l10 = Ld[c, 1, 0] / l00
        l20 = Ld[c, 2, 0] / l00
        a = Ld[c, 1, 1] - l10 * l10
        if not a > 0.0:
            return False
        l11 = np.sqrt(a)
        l21 = (Ld[c, 2, 1] - l20 * l10) / l11
        a = Ld[c, 2, 2] - l20 * l20 - l21 * l21
        if not a > 0.0:
            return False
        l22 = np.sqrt(a)
        # the diagonal of Ld holds the reciprocals 1 / l_ii (solves multiply instead of divide)
        i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
        Ld[c, 0, 0], Ld[c, 0, 1], Ld[c, 0, 2] = i00, 0.0, 0.0
        Ld[c, 1, 0], Ld[c, 1, 1], Ld[c, 1, 2] = l10, i11, 0.0
        Ld[c, 2, 0], Ld[c, 2, 1], Ld[c, 2, 2] = l20, l21, i22
        for e in range(col_ptr[c], col_ptr[c + 1]):
            for r in range(3):  # row r of L_e = L_cc^-1 (row r of S_e)
                y0 = Lo[e, r, 0] * i00
                y1 = (Lo[e, r, 1] - l10 * y0) * i11
                y2 = (Lo[e, r, 2] - l20 * y0 - l21 * y1) * i22
                Lo[e, r, 0], Lo[e, r, 1], Lo[e, r, 2] = y0, y1, y2
        for u in range(upd_ptr[c], upd_ptr[c + 1]):
            ea, eb, t = upd_a[u], upd_b[u], upd_t[u]
            if t < 0:
                rr = ent_row[ea]
                for r in range(3):
                    for q in range(r + 1):  # the lower triangle is all the factorisation reads
                        Ld[rr, r, q] -= Lo[ea, r, 0] * Lo[ea, q, 0] + Lo[ea, r, 1] * Lo[ea, q, 1] + Lo[ea, r, 2] * Lo[ea, q, 2]
            else:
                for r in range(3):
                    for q in range(3):
                        Lo[t, r, q] -= Lo[ea, r, 0] * Lo[eb, q, 0] + Lo[ea, r, 1] * Lo[eb, q, 1] + Lo[ea, r, 2] * Lo[eb, q, 2]
    return True


@njit(cache=True)
def solve(Ld, Lo, c0, c1, col_ptr, ent_row, y):  # pragma: no cover - compiled
    """In place: y (17, 3) by position <- S^-1 y on positions c0..c1-1, S = L L^T from `factor`.
    Forward L z = y (z_c = L_cc^-1 y_c, y_row(e) -= L_e z_c), then back L^T x = z
    (x_c = L_cc^-T (z_c - sum_e L_e^T x_row(e)))."""
    for c in range(c0, c1):
        z0 = y[c, 0] * Ld[c, 0, 0]
        z1 = (y[c, 1] - Ld[c, 1, 0] * z0) * Ld[c, 1, 1]
        z2 = (y[c, 2] - Ld[c, 2, 0] * z0 - Ld[c, 2, 1] * z1) * Ld[c, 2, 2]
        y[c, 0], y[c, 1], y[c, 2] = z0, z1, z2
        for e in range(col_ptr[c], col_ptr[c + 1]):
            r = ent_row[e]
            for q in range(3):
                y[r, q] -= Lo[e, q, 0] * z0 + Lo[e, q, 1] * z1 + Lo[e, q, 2] * z2
    for c in range(c1 - 1, c0 - 1, -1):
        v0, v1, v2 = y[c, 0], y[c, 1], y[c, 2]
        for e in range(col_ptr[c], col_ptr[c + 1]):
            r = ent_row[e]
            v0 -= Lo[e, 0, 0] * y[r, 0] + Lo[e, 1, 0] * y[r, 1] + Lo[e, 2, 0] * y[r, 2]
            v1 -= Lo[e, 0, 1] * y[r, 0] + Lo[e, 1, 1] * y[r, 1] + Lo[e, 2, 1] * y[r, 2]
            v2 -= Lo[e, 0, 2] * y[r, 0] + Lo[e, 1, 2] * y[r, 1] + Lo[e, 2, 2] * y[r, 2]
        x2 = v2 * Ld[c, 2, 2]
        x1 = (v1 - Ld[c, 2, 1] * x2) * Ld[c, 1, 1]
        x0 = (v0 - Ld[c, 1, 0] * x1 - Ld[c, 2, 0] * x2) * Ld[c, 0, 0]
        y[c, 0], y[c, 1], y[c, 2] = x0, x1, x2


@njit(cache=True)
def _step(D, M, g, lam, joint_at, comp_ptr, col_ptr, ent_row, upd_ptr, upd_a, upd_b, upd_t, bone_ent,
          Ld, Lo, y, delta):  # pragma: no cover - compiled
    """delta (17, 3) <- -(H + lam diag(H))^-1 g; False (delta untouched) if not positive definite."""
    for ci in range(comp_ptr.shape[0] - 1):
        if not factor(D, M, 1.0, lam, 0.0, comp_ptr[ci], comp_ptr[ci + 1], joint_at, col_ptr, ent_row,
                      upd_ptr, upd_a, upd_b, upd_t, bone_ent, Ld, Lo):
            return False
    n = joint_at.shape[0]
    for c in range(n):
        for q in range(3):
            y[c, q] = -g[joint_at[c], q]
    for ci in range(comp_ptr.shape[0] - 1):
        solve(Ld, Lo, comp_ptr[ci], comp_ptr[ci + 1], col_ptr, ent_row, y)
    for c in range(n):
        for q in range(3):
            delta[joint_at[c], q] = y[c, q]
    return True


@njit(cache=True)
def _pred(D, g, delta, lam):  # pragma: no cover - compiled
    """Predicted decrease of the damped step: (lam delta^T diag(H) delta - g.delta) / 2."""
    s, gd = 0.0, 0.0
    for j in range(delta.shape[0]):
        for q in range(3):
            s += D[j, q, q] * delta[j, q] * delta[j, q]
            gd += g[j, q] * delta[j, q]
    return 0.5 * (lam * s - gd)


@njit(cache=True)
def _inverse_columns(Ld, Lo, c, c1, col_ptr, ent_row, Y):  # pragma: no cover - compiled
    """Rows at positions c..c1-1 of the three columns of S^-1 at position c (S = L L^T):
    Y (17, 3, 3), Y[r, :, q] = (S^-1 e_(c, q)) at position r. Forward L z = e only from
    position c on (z is 0 before it), back L^T x = z only down to position c (the rows above
    follow by symmetry)."""
    for r in range(c, c1):
        for i in range(3):
            for q in range(3):
                Y[r, i, q] = 0.0
    for q in range(3):
        Y[c, q, q] = 1.0
    for r in range(c, c1):  # forward
        for q in range(3):
            z0 = Y[r, 0, q] * Ld[r, 0, 0]
            z1 = (Y[r, 1, q] - Ld[r, 1, 0] * z0) * Ld[r, 1, 1]
            z2 = (Y[r, 2, q] - Ld[r, 2, 0] * z0 - Ld[r, 2, 1] * z1) * Ld[r, 2, 2]
            Y[r, 0, q], Y[r, 1, q], Y[r, 2, q] = z0, z1, z2
        for e in range(col_ptr[r], col_ptr[r + 1]):
            t = ent_row[e]
            for i in range(3):
                for q in range(3):
                    Y[t, i, q] -= Lo[e, i, 0] * Y[r, 0, q] + Lo[e, i, 1] * Y[r, 1, q] + Lo[e, i, 2] * Y[r, 2, q]
    for r in range(c1 - 1, c - 1, -1):  # back
        for q in range(3):
            v0, v1, v2 = Y[r, 0, q], Y[r, 1, q], Y[r, 2, q]
            for e in range(col_ptr[r], col_ptr[r + 1]):
                t = ent_row[e]
                v0 -= Lo[e, 0, 0] * Y[t, 0, q] + Lo[e, 1, 0] * Y[t, 1, q] + Lo[e, 2, 0] * Y[t, 2, q]
                v1 -= Lo[e, 0, 1] * Y[t, 0, q] + Lo[e, 1, 1] * Y[t, 1, q] + Lo[e, 2, 1] * Y[t, 2, q]
                v2 -= Lo[e, 0, 2] * Y[t, 0, q] + Lo[e, 1, 2] * Y[t, 1, q] + Lo[e, 2, 2] * Y[t, 2, q]
            x2 = v2 * Ld[r, 2, 2]
            x1 = (v1 - Ld[r, 2, 1] * x2) * Ld[r, 1, 1]
            x0 = (v0 - Ld[r, 1, 0] * x1 - Ld[r, 2, 0] * x2) * Ld[r, 0, 0]
            Y[r, 0, q], Y[r, 1, q], Y[r, 2, q] = x0, x1, x2


@njit(cache=True)
def _laplace_factor(D, M, joint_at, comp_ptr, col_ptr, ent_row, upd_ptr, upd_a, upd_b, upd_t, bone_ent,
                    Ld, Lo, Dg, Mg, x, A2, m, k, l, w2, ia, ib, g):  # pragma: no cover - compiled
    """Block Cholesky S = L L^T of S = H / 2 + 1e-12 I into Ld, Lo (every component; the
    components' blocks are disjoint), H the exact Hessian (D, M); a component whose exact
    Hessian is not positive definite takes the guarded one (evaluated at x into Dg, Mg).
    False if even that fails (the caller then uses the numpy reference)."""
    guarded = False
    for ci in range(comp_ptr.shape[0] - 1):
        c0, c1 = comp_ptr[ci], comp_ptr[ci + 1]
        ok = factor(D, M, 0.5, 0.0, 1e-12, c0, c1, joint_at, col_ptr, ent_row, upd_ptr, upd_a, upd_b,
                    upd_t, bone_ent, Ld, Lo)
        if not ok:
            if not guarded:
                derivatives(x, A2, m, k, l, w2, ia, ib, False, Dg, Mg, g)
                guarded = True
            if not factor(Dg, Mg, 0.5, 0.0, 1e-12, c0, c1, joint_at, col_ptr, ent_row, upd_ptr, upd_a,
                          upd_b, upd_t, bone_ent, Ld, Lo):
                return False
    return True


@njit(cache=True)
def _covariance(Ld, Lo, joint_at, comp_ptr, col_ptr, ent_row, Y, cov):  # pragma: no cover - compiled
    """Laplace covariance S^-1 = (H / 2 + 1e-12 I)^-1 into cov (51, 51) (zero between
    components) from the factor of `_laplace_factor`, column block by column block
    (`_inverse_columns`, the lower triangle mirrored). Y (17, 3, 3) scratch."""
    for ci in range(comp_ptr.shape[0] - 1):
        c0, c1 = comp_ptr[ci], comp_ptr[ci + 1]
        for c in range(c0, c1):
            _inverse_columns(Ld, Lo, c, c1, col_ptr, ent_row, Y)
            jc = joint_at[c]
            for r in range(c, c1):
                jr = joint_at[r]
                for i in range(3):
                    for q in range(3):
                        v = Y[r, i, q]
                        cov[3 * jr + i, 3 * jc + q] = v
                        cov[3 * jc + q, 3 * jr + i] = v


@njit(cache=True)
def _projected_covariance(Ld, Lo, joint_at, comp_ptr, col_ptr, ent_row, G, Z, y, C):  # pragma: no cover - compiled
    """Projected Laplace covariance C (r, r) = G S^-1 G^T, S = H / 2 + 1e-12 I, of the linear
    map G (r, 51) from the factor of `_laplace_factor`: r block solves instead of S^-1,

        Z_i = S^-1 g_i  (g_i = row i of G),   C_ij = C_ji = g_j . Z_i  (j <= i).

    Z (r, 51) and y (17, 3) scratch."""
    r = G.shape[0]
    nj = joint_at.shape[0]
    for i in range(r):
        for c in range(nj):
            jc = joint_at[c]
            for q in range(3):
                y[c, q] = G[i, 3 * jc + q]
        for ci in range(comp_ptr.shape[0] - 1):
            solve(Ld, Lo, comp_ptr[ci], comp_ptr[ci + 1], col_ptr, ent_row, y)
        for c in range(nj):
            jc = joint_at[c]
            for q in range(3):
                Z[i, 3 * jc + q] = y[c, q]
    for i in range(r):
        for j in range(i + 1):
            v = 0.0
            for t in range(G.shape[1]):
                v += G[j, t] * Z[i, t]
            C[i, j] = v
            C[j, i] = v


@njit(f"void({_F8_4}, {_F8_3}, {_F8_1}, {_F8_2}, {_F8_2}, {_F8_3}, int64, float64, {_I8_1}, {_I8_1}, "
      f"{_I8_1}, {_I8_1}, {_I8_1}, {_I8_1}, {_I8_1}, {_I8_1}, {_I8_1}, {_I8_1}, {_I8_1}, "
      f"{_F8_3}, boolean, {_F8_3}, {_F8_1}, int64[::1], boolean[::1], {_F8_3}, boolean[::1])", cache=True)
def newton_batch(A2, m, k, l, w2, x0, max_iter, tol, ia, ib, joint_at, comp_ptr, col_ptr, ent_row,
                 upd_ptr, upd_a, upd_b, upd_t, bone_ent, G, project, out_x, out_cost, out_iters, out_conv,
                 out_cov, out_cov_ok):  # pragma: no cover - compiled
    """Damped Newton for P people, one after the other (step for step its numpy specification).

    A2 (P, 17, 3, 3) = 2 A, m (P, 17, 3), k (P,), l and w2 = 2 w (P, B), x0 (P, 17, 3) ->
    out_x (P, 17, 3), out_cost (P,), out_iters (P,), out_conv (P,), out_cov the Laplace
    covariance Cov = (H / 2 + 1e-12 I)^-1: (P, 51, 51), or with project its projection
    G_p Cov G_p^T (P, r, r) by the maps G (P, r, 51) (r solves instead of Cov; without
    project G is not read and may be empty), out_cov_ok (P,) (False: the covariance must be
    computed elsewhere).

    Per iteration: delta = -(H + lam diag(H))^-1 g (if the exact Hessian is not positive
    definite, the guarded one for this step); pred = (lam delta^T diag(H) delta - g.delta) / 2;
    stop (converged) if pred <= tol cost; else evaluate x + delta: gain > 0 accepts,
    lam *= max(1/3, 1 - (2 rho - 1)^3), rho = gain / pred, converged if gain <= tol cost,
    the exact Hessian from now on if gain < 1 % of the cost; gain <= 0 rejects, lam *= nu,
    nu *= 2, stop if pred <= tol cost (converged) or lam > 1e12.
    """
    P = x0.shape[0]
    nj = x0.shape[1]
    nb = ia.shape[0]
    ne = ent_row.shape[0]
    D = np.empty((nj, 3, 3))
    M = np.empty((nb, 3, 3))
    g = np.empty((nj, 3))
    Dn = np.empty((nj, 3, 3))
    Mn = np.empty((nb, 3, 3))
    gn = np.empty((nj, 3))
    Dg = np.empty((nj, 3, 3))
    Mg = np.empty((nb, 3, 3))
    gg = np.empty((nj, 3))
    Ld = np.empty((nj, 3, 3))
    Lo = np.empty((max(ne, 1), 3, 3))
    y = np.empty((nj, 3))
    Y = np.empty((nj, 3, 3))
    Z = np.empty((G.shape[1], 3 * nj))
    delta = np.zeros((nj, 3))
    xt = np.empty((nj, 3))
    for p in range(P):
        x = out_x[p]
        x[:, :] = x0[p]
        lam, nu, exact = 0.05, 2.0, False
        cost = derivatives(x, A2[p], m[p], k[p], l[p], w2[p], ia, ib, False, D, M, g)
        d_exact = False  # whether D, M, g (at x) hold the exact Hessian
        conv = False
        it = 0
        while it < max_iter:
            it += 1
            ok = _step(D, M, g, lam, joint_at, comp_ptr, col_ptr, ent_row, upd_ptr, upd_a, upd_b, upd_t,
                       bone_ent, Ld, Lo, y, delta)
            Dp = D
            if not ok and exact:  # the exact Hessian is not PD here: the guarded one for this step
                derivatives(x, A2[p], m[p], k[p], l[p], w2[p], ia, ib, False, Dg, Mg, gg)
                ok = _step(Dg, Mg, g, lam, joint_at, comp_ptr, col_ptr, ent_row, upd_ptr, upd_a, upd_b,
                           upd_t, bone_ent, Ld, Lo, y, delta)
                Dp = Dg
            if not ok:  # not reachable with PD data terms: no step, damp harder
                delta[:, :] = 0.0
            pred = _pred(Dp, g, delta, lam)
            scale = max(abs(cost), 1e-12)
            if ok and pred <= tol * scale:
                conv = True
                break
            for j in range(nj):
                for q in range(3):
                    xt[j, q] = x[j, q] + delta[j, q]
            c_new = derivatives(xt, A2[p], m[p], k[p], l[p], w2[p], ia, ib, exact, Dn, Mn, gn)
            gain = cost - c_new
            if gain > 0:
                rho = gain / max(pred, 1e-300)
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                x[:, :] = xt
                cost = c_new
                D, Dn = Dn, D
                M, Mn = Mn, M
                g, gn = gn, g
                d_exact = exact
                if gain <= tol * scale:
                    conv = True
                    break
                elif gain < 0.01 * scale:
                    exact = True
            else:
                lam *= nu
                nu *= 2.0
                if pred <= tol * scale or lam > 1e12:
                    conv = pred <= tol * scale
                    break
        out_cost[p] = cost
        out_iters[p] = it
        out_conv[p] = conv
        # Laplace covariance (or its projection) from the exact Hessian at the solution (already in
        # D, M if the last accepted step was evaluated with it: the same values, not recomputed)
        if not d_exact:
            derivatives(x, A2[p], m[p], k[p], l[p], w2[p], ia, ib, True, D, M, g)
        out_cov[p, :, :] = 0.0
        ok = _laplace_factor(D, M, joint_at, comp_ptr, col_ptr, ent_row, upd_ptr, upd_a, upd_b, upd_t,
                             bone_ent, Ld, Lo, Dg, Mg, x, A2[p], m[p], k[p], l[p], w2[p], ia, ib, gg)
        out_cov_ok[p] = ok
        if ok and project:
            _projected_covariance(Ld, Lo, joint_at, comp_ptr, col_ptr, ent_row, G[p], Z, y, out_cov[p])
        elif ok:
            _covariance(Ld, Lo, joint_at, comp_ptr, col_ptr, ent_row, Y, out_cov[p])


# ----------------------------------------------------------------------------------------------
# Data terms (the quadratic part of eq. 7) and its centred form
# ----------------------------------------------------------------------------------------------


@njit(cache=True)
def adjugate3(S, W):  # pragma: no cover - compiled
    """W (3, 3) = adj(S), the adjugate of S (3, 3) (S^-1 = adj(S) / det S); returns det S."""
    W[0, 0] = S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1]
    W[0, 1] = S[0, 2] * S[2, 1] - S[0, 1] * S[2, 2]
    W[0, 2] = S[0, 1] * S[1, 2] - S[0, 2] * S[1, 1]
    W[1, 0] = S[1, 2] * S[2, 0] - S[1, 0] * S[2, 2]
    W[1, 1] = S[0, 0] * S[2, 2] - S[0, 2] * S[2, 0]
    W[1, 2] = S[0, 2] * S[1, 0] - S[0, 0] * S[1, 2]
    W[2, 0] = S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]
    W[2, 1] = S[0, 1] * S[2, 0] - S[0, 0] * S[2, 1]
    W[2, 2] = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    return S[0, 0] * W[0, 0] + S[0, 1] * W[1, 0] + S[0, 2] * W[2, 0]


@njit(cache=True)
def _add_information(cov, mean, valid, A, b, c, observed):  # pragma: no cover - compiled
    """Add the Gaussians mean (17, 3), cov (17, 3, 3) of the valid joints (17,) to one person's
    A_j += W, b_j += W mu, c += mu^T W mu, W = sym(cov)^-1 by the adjugate,
    W = adj(S) / det(S), S = (cov + cov^T) / 2; a covariance whose inverse is not finite or has
    trace(W) <= 0 is ignored (as an invalid joint). observed_j |= (W_00 > 0).

    S is exactly symmetric, so is adj(S) (its off-diagonal cofactors are the same two products,
    S_02 S_12 - S_01 S_22 etc., in either order): six cofactors in scalars (`adjugate3`'s
    formulas, the same rounding), no scratch arrays."""
    for j in range(cov.shape[0]):
        if not valid[j]:
            continue
        # S = (cov + cov^T) / 2 entry by entry (the diagonal too: the same rounding, also on overflow)
        s00 = 0.5 * (cov[j, 0, 0] + cov[j, 0, 0])
        s11 = 0.5 * (cov[j, 1, 1] + cov[j, 1, 1])
        s22 = 0.5 * (cov[j, 2, 2] + cov[j, 2, 2])
        s01 = 0.5 * (cov[j, 0, 1] + cov[j, 1, 0])
        s02 = 0.5 * (cov[j, 0, 2] + cov[j, 2, 0])
        s12 = 0.5 * (cov[j, 1, 2] + cov[j, 2, 1])
        # adj(S), upper triangle
        w00 = s11 * s22 - s12 * s12
        w01 = s02 * s12 - s01 * s22
        w02 = s01 * s12 - s02 * s11
        w11 = s00 * s22 - s02 * s02
        w12 = s02 * s01 - s00 * s12
        w22 = s00 * s11 - s01 * s01
        det = s00 * w00 + s01 * w01 + s02 * w02
        if not (det != 0.0 and np.isfinite(det)):
            continue
        w00, w01, w02, w11, w12, w22 = w00 / det, w01 / det, w02 / det, w11 / det, w12 / det, w22 / det
        if not (np.isfinite(w00) and np.isfinite(w01) and np.isfinite(w02) and np.isfinite(w11)
                and np.isfinite(w12) and np.isfinite(w22)) or not (w00 + w11 + w22) > 0.0:
            continue
        m0, m1, m2 = mean[j, 0], mean[j, 1], mean[j, 2]
        wm0 = w00 * m0 + w01 * m1 + w02 * m2
        wm1 = w01 * m0 + w11 * m1 + w12 * m2
        wm2 = w02 * m0 + w12 * m1 + w22 * m2
        b[j, 0] += wm0
        b[j, 1] += wm1
        b[j, 2] += wm2
        c[0] += wm0 * m0
        c[0] += wm1 * m1
        c[0] += wm2 * m2
        A[j, 0, 0] += w00
        A[j, 0, 1] += w01
        A[j, 0, 2] += w02
        A[j, 1, 0] += w01
        A[j, 1, 1] += w11
        A[j, 1, 2] += w12
        A[j, 2, 0] += w02
        A[j, 2, 1] += w12
        A[j, 2, 2] += w22
        if w00 > 0.0:
            observed[j] = True


@njit(cache=True)
def quadratic_sums(view_mean, view_cov, view_valid, view_person, n_persons, lidar_mean, lidar_cov,
                   lidar_valid, lidar_person):  # pragma: no cover - compiled
    """Sum every view's (V, 17, ...) and every LiDAR constraint set's (L, 17, ...) Gaussians per
    person joint (view v belongs to person view_person[v], LiDAR set i to lidar_person[i]):
    A (P, 17, 3, 3) = sum Sigma^-1, b (P, 17, 3) = sum Sigma^-1 mu, c (P,) = sum mu^T Sigma^-1 mu,
    observed (P, 17) (any information)."""
    nj = view_mean.shape[1]
    A = np.zeros((n_persons, nj, 3, 3))
    b = np.zeros((n_persons, nj, 3))
    c = np.zeros(n_persons)
    observed = np.zeros((n_persons, nj), dtype=np.bool_)
    for v in range(view_mean.shape[0]):
        p = view_person[v]
        _add_information(view_cov[v], view_mean[v], view_valid[v], A[p], b[p], c[p:p + 1], observed[p])
    for i in range(lidar_mean.shape[0]):
        p = lidar_person[i]
        _add_information(lidar_cov[i], lidar_mean[i], lidar_valid[i], A[p], b[p], c[p:p + 1], observed[p])
    return A, b, c, observed


@njit(cache=True)
def centred_form(A, b, c, observed, init, w_unobserved):  # pragma: no cover - compiled
    """With the weak prior w_u |x_j - x0_j|^2 on unobserved joints (A_j += w_u I, b_j += w_u x0_j,
    c += w_u |x0_j|^2), the data terms in centred form sum_j (x_j - m_j)^T A_j (x_j - m_j) + k:
    m_j = A_j^-1 b_j (adjugate), k = c - sum_j b_j^T m_j. -> A' (P, 17, 3, 3), m (P, 17, 3), k (P,)."""
    P, nj = A.shape[0], A.shape[1]
    Ao = A.copy()
    m = np.zeros((P, nj, 3))
    k = c.copy()
    W = np.empty((3, 3))
    bb = np.empty(3)
    for p in range(P):
        for j in range(nj):
            S = Ao[p, j]
            for r in range(3):
                bb[r] = b[p, j, r]
            if not observed[p, j]:
                for r in range(3):
                    S[r, r] += w_unobserved
                    bb[r] += w_unobserved * init[p, j, r]
                    k[p] += w_unobserved * init[p, j, r] * init[p, j, r]
            det = adjugate3(S, W)
            for r in range(3):
                mr = (W[r, 0] * bb[0] + W[r, 1] * bb[1] + W[r, 2] * bb[2]) / det
                m[p, j, r] = mr
                k[p] -= bb[r] * mr
    return Ao, m, k


@njit(cache=True, error_model="numpy")
def inv3_batch(m):  # pragma: no cover - compiled
    """Inverses (N, 3, 3) of m (N, 3, 3) by the adjugate, inv = adj(m) / det(m); inf / NaN where
    m is singular (numpy error model: no exception)."""
    out = np.empty_like(m)
    for i in range(m.shape[0]):
        det = adjugate3(m[i], out[i])
        for r in range(3):
            for q in range(3):
                out[i, r, q] /= det
    return out


@njit(cache=True)
def ray_axis_batch(cov):  # pragma: no cover - compiled
    """Dominant eigenvector (N, 3) of cov (N, 3, 3): 3 power iterations v <- C v / max(|C v|, 1e-300)
    from v = -e_z, then the sign that points down (v_z <= 0)."""
    out = np.empty((cov.shape[0], 3))
    for i in range(cov.shape[0]):
        v0, v1, v2 = 0.0, 0.0, -1.0
        for _ in range(3):
            w0 = cov[i, 0, 0] * v0 + cov[i, 0, 1] * v1 + cov[i, 0, 2] * v2
            w1 = cov[i, 1, 0] * v0 + cov[i, 1, 1] * v1 + cov[i, 1, 2] * v2
            w2 = cov[i, 2, 0] * v0 + cov[i, 2, 1] * v1 + cov[i, 2, 2] * v2
            n = max(np.sqrt(w0 * w0 + w1 * w1 + w2 * w2), 1e-300)
            v0, v1, v2 = w0 / n, w1 / n, w2 / n
        if v2 > 0:
            v0, v1, v2 = -v0, -v1, -v2
        out[i, 0], out[i, 1], out[i, 2] = v0, v1, v2
    return out


@njit(cache=True, error_model="numpy")
def person_centers_batch(A, b, observed, center_joints):  # pragma: no cover - compiled
    """Horizontal centre (P, 2) of each person: the fused joint means m_j = A_j^-1 b_j of the
    observed `center_joints` averaged with weights w_j = A_j,00 + A_j,11 (their horizontal
    information), c = sum_j w_j m_j,xy / sum_j w_j; if none of them is observed, the same over
    every observed joint; (0, 0) if nothing is. A (P, 17, 3, 3), b (P, 17, 3), observed (P, 17)."""
    P, nj = A.shape[0], A.shape[1]
    out = np.zeros((P, 2))
    for p in range(P):
        for attempt in range(2):
            sx, sy, sw = 0.0, 0.0, 0.0
            nsel = center_joints.shape[0] if attempt == 0 else nj
            for t in range(nsel):
                j = center_joints[t] if attempt == 0 else t
                if not observed[p, j]:
                    continue
                a = A[p, j]
                c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
                c01 = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
                c02 = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
                c10 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
                c11 = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
                c12 = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
                c20 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
                det = a[0, 0] * c00 + a[0, 1] * c10 + a[0, 2] * c20
                mx = (c00 * b[p, j, 0] + c01 * b[p, j, 1] + c02 * b[p, j, 2]) / det
                my = (c10 * b[p, j, 0] + c11 * b[p, j, 1] + c12 * b[p, j, 2]) / det
                w = a[0, 0] + a[1, 1]
                sx += w * mx
                sy += w * my
                sw += w
            if sw > 0 or attempt == 1:
                out[p, 0] = sx / max(sw, 1e-300)
                out[p, 1] = sy / max(sw, 1e-300)
                break
    return out
