"""Compiled (numba) kernels of cross-node association and planar fusion, on 2x2 blocks.

The same mathematics as the numpy in `association.py` (`mahalanobis_cost`) and in the
specification tests/reference/fusion_kernel_spec.py (`inv2`, the information-form cluster update
of `cluster_rows`, the covariance floor of `detection_rows`), operation for operation, and the
per-cluster sums and selections of `fusion.fuse_frames` (their numpy forms are the references of
tests/test_cl_fusion_kernel.py). Arrays (float64 unless
said, C-contiguous); n detections (rows), N clusters:

    pos (n, 2), cov (n, 2, 2)      planar position estimates and their covariances
    info (n, 2, 2), infop (n, 2)   their information form C^-1, C^-1 p
    cid (n,) int64                 cluster of each row
    c_info (., 2, 2), c_infop (., 2), c_cls (.,) int64, c_pos (., 2), c_cov (., 2, 2)
                                   per cluster: sum C^-1, sum C^-1 p, class, and the estimate

Numba, not numpy: a 4-node x 10-person instant is a few hundred 2x2 operations, but the
numpy form needs ~100 array calls at ~2-5 us of call overhead each; compiled code does all
of it in a few microseconds. The kernels are compiled eagerly with explicit signatures and
cached on disk (`cache=True`), so importing this module is the warm-up (a process pays
compilation once per installation, then a cache load).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from central_layer.tracking_kernel import wrap_angle  # the one wrap (schemas.geometry), compiled

_F8_1 = "float64[::1]"
_F8_2 = "float64[:, ::1]"
_F8_3 = "float64[:, :, ::1]"
_I8_1 = "int64[::1]"
_I8_2 = "int64[:, ::1]"
_B_1 = "boolean[::1]"
_B_2 = "boolean[:, ::1]"

DET_FLOOR = 1e-18  # floor of det S in the Mahalanobis cost (a degenerate S would divide by 0)


@njit(cache=True)
def _pair_d2(pa, Ca, i, pb, Cb, j):  # pragma: no cover - compiled
    """The squared Mahalanobis distance of pair (i, j) (`association.mahalanobis_cost`): positions
    pa[i, :2], pb[j, :2], covariances Ca[i, :2, :2], Cb[j, :2, :2]. S = Ca + Cb = [[a, b], [c, d]],
    det = max(a d - b c, 1e-18) (NaN -> 1e-18), delta = pa - pb = (dx, dy):

        d^2 = (d dx^2 - (b + c) dx dy + a dy^2) / det.

    Returns d^2, det, dx, dy."""
    a = Ca[i, 0, 0] + Cb[j, 0, 0]
    b = Ca[i, 0, 1] + Cb[j, 0, 1]
    c = Ca[i, 1, 0] + Cb[j, 1, 0]
    d = Ca[i, 1, 1] + Cb[j, 1, 1]
    det = a * d - b * c
    if not det > DET_FLOOR:
        det = DET_FLOOR
    dx = pa[i, 0] - pb[j, 0]
    dy = pa[i, 1] - pb[j, 1]
    return (d * dx * dx - (b + c) * dx * dy + a * dy * dy) / det, det, dx, dy


@njit(f"void({_F8_2}, {_F8_3}, {_I8_1}, {_F8_2}, {_F8_3}, {_I8_1}, float64, float64, {_F8_2}, {_B_2})",
      cache=True)
def gated_costs(pa, Ca, cls_a, pb, Cb, cls_b, gate_chi2, gate_m, cost, admissible):  # pragma: no cover - compiled
    """Negative log-likelihood costs and the gate of every pair (`association.mahalanobis_cost`).

    pa (N, 2), Ca (N, 2, 2), cls_a (N,), pb (M, 2), Cb (M, 2, 2), cls_b (M,) -> cost (N, M),
    admissible (N, M). Per pair, d^2, det S and delta = pa - pb from `_pair_d2`:

        cost = d^2 + log det,
        admissible = d^2 <= gate_chi2  and  |delta| <= gate_m  and  cls_a == cls_b.
    """
    for i in range(pa.shape[0]):
        for j in range(pb.shape[0]):
            d2, det, dx, dy = _pair_d2(pa, Ca, i, pb, Cb, j)
            cost[i, j] = d2 + math.log(det)
            admissible[i, j] = d2 <= gate_chi2 and math.hypot(dx, dy) <= gate_m and cls_a[i] == cls_b[j]


@njit(cache=True)
def _gate(pa, Ca, cls_a, pb, Cb, cls_b, gate_chi2, gate_m, admissible):  # pragma: no cover - compiled
    """The gate admissible (N, M) of `gated_costs` alone (no costs)."""
    for i in range(pa.shape[0]):
        for j in range(pb.shape[0]):
            d2, _, dx, dy = _pair_d2(pa, Ca, i, pb, Cb, j)
            admissible[i, j] = d2 <= gate_chi2 and math.hypot(dx, dy) <= gate_m and cls_a[i] == cls_b[j]


@njit(cache=True)
def _inv2(C, out):  # pragma: no cover - compiled
    """out (2, 2) = C^-1 = [[d, -b], [-c, a]] / (a d - b c) for C (2, 2) = [[a, b], [c, d]]."""
    a, b, c, d = C[0, 0], C[0, 1], C[1, 0], C[1, 1]
    det = a * d - b * c
    out[0, 0] = d / det
    out[0, 1] = -b / det
    out[1, 0] = -c / det
    out[1, 1] = a / det


@njit(cache=True)
def _matvec2(M, x, out):  # pragma: no cover - compiled
    """out (2,) = M x for M (2, 2), x (2,)."""
    out[0] = M[0, 0] * x[0] + M[0, 1] * x[1]
    out[1] = M[1, 0] * x[0] + M[1, 1] * x[1]


@njit(f"void({_F8_2}, {_F8_3}, float64, float64, {_F8_2}, {_F8_3}, {_F8_1}, {_F8_1})", cache=True)
def detection_rows(pose, pose_cov, floor_var, yaw_floor_var, pos, cov, yaw, yaw_var):  # pragma: no cover - compiled
    """The tracker-measurement rows of node detections (`fusion.fuse_frames`).

    pose (n, 3) [x, y, yaw], pose_cov (n, 3, 3) -> pos (n, 2), cov (n, 2, 2), yaw (n,), yaw_var (n,):

        C = (C_xy + C_xy^T) / 2 + floor_var I,  yaw_var = C_yaw + yaw_floor_var.
    """
    for n in range(pose.shape[0]):
        pos[n, 0] = pose[n, 0]
        pos[n, 1] = pose[n, 1]
        yaw[n] = pose[n, 2]
        yaw_var[n] = pose_cov[n, 2, 2] + yaw_floor_var
        for i in range(2):
            for j in range(2):
                cov[n, i, j] = 0.5 * (pose_cov[n, i, j] + pose_cov[n, j, i])
        cov[n, 0, 0] += floor_var
        cov[n, 1, 1] += floor_var


@njit(f"void({_F8_3}, {_F8_2}, {_F8_3}, {_F8_2})", cache=True)
def information(cov, pos, info, infop):  # pragma: no cover - compiled
    """info (n, 2, 2) = C^-1 and infop (n, 2) = C^-1 p of cov (n, 2, 2), pos (n, 2)."""
    for n in range(pos.shape[0]):
        _inv2(cov[n], info[n])
        _matvec2(info[n], pos[n], infop[n])


@njit(f"int64({_I8_1}, {_I8_1}, {_B_2}, {_I8_2}, {_B_1}, {_B_1})", cache=True)
def split_assignment(rows, cols, admissible, pairs, free_r, free_c):  # pragma: no cover - compiled
    """Keep the admissible pairs of a full assignment rows (K,), cols (K,) on admissible (N, M):
    pairs[:k] (., 2) the kept (row, col) in the given order, free_r (N,) and free_c (M,) True where
    unmatched; returns k."""
    free_r[:] = True
    free_c[:] = True
    k = 0
    for t in range(rows.shape[0]):
        r, c = rows[t], cols[t]
        if admissible[r, c]:
            pairs[k, 0] = r
            pairs[k, 1] = c
            free_r[r] = False
            free_c[c] = False
            k += 1
    return k


@njit(f"int64({_B_2}, {_I8_1}, {_I8_1})", cache=True)
def disjoint_pairs(admissible, rows, cols):  # pragma: no cover - compiled
    """The admissible entries of admissible (N, M) as pairs rows[:k], cols[:k] (row-major order) if
    they are disjoint (at most one per row and per column); returns k, or -1 if they are not.

    Disjoint admissible pairs are the admissible part of every minimum-cost assignment on the
    priced-out costs (`association._hungarian`): leaving one out adds an inadmissible entry,
    which costs more than all admissible costs together. rows, cols: (min(N, M),) or longer.
    """
    col_used = np.zeros(admissible.shape[1], np.bool_)
    k = 0
    for r in range(admissible.shape[0]):
        found = False
        for c in range(admissible.shape[1]):
            if admissible[r, c]:
                if found or col_used[c]:
                    return -1
                found = True
                col_used[c] = True
                rows[k] = r
                cols[k] = c
                k += 1
    return k


@njit(f"int64({_F8_2}, {_F8_3}, {_F8_2}, {_F8_3}, {_I8_1}, int64, float64, {_I8_1}, {_I8_1})", cache=True)
def disjoint_track_pairs(x, P, pos, cov, cls, c, gate_chi2, rows, cols):  # pragma: no cover - compiled
    """The gate of K tracks against the detections of class c, and its admissible pairs if they are
    disjoint (`association.associate_tracks`).

    Tracks: positions x[:, :2], covariances P[:, :2, :2] of x (K, n), P (K, n, n) (n >= 2, the
    tracker's states); detections pos (D, 2), cov (D, 2, 2), cls (D,). Pair (i, d) with cls[d] == c
    is admissible if d^2 <= gate_chi2 (`_pair_d2`); there is no distance gate. If every track and
    every detection has at most one admissible pair, they are rows[:k] (tracks), cols[:k]
    (detection rows) in row-major order (rows, cols: (K,) or longer) and k is returned
    (`disjoint_pairs`), else -1.
    """
    col_used = np.zeros(pos.shape[0], np.bool_)
    k = 0
    for i in range(x.shape[0]):
        found = False
        for j in range(pos.shape[0]):
            if cls[j] != c:
                continue
            if _pair_d2(x, P, i, pos, cov, j)[0] <= gate_chi2:
                if found or col_used[j]:
                    return -1
                found = True
                col_used[j] = True
                rows[k] = i
                cols[k] = j
                k += 1
    return k


@njit(f"int64({_I8_1}, {_I8_1}, {_B_2}, int64, {_F8_3}, {_F8_2}, {_I8_1}, {_F8_3}, {_F8_2}, {_I8_1}, "
      f"{_F8_2}, {_F8_3}, {_I8_1}, int64)", cache=True)
def merge_node(rows, cols, admissible, a, info, infop, cls, c_info, c_infop, c_cls, c_pos, c_cov, cid,
               nc):  # pragma: no cover - compiled
    """Merge one node's m detections (rows a..a+m-1, m = admissible.shape[1]) into the nc clusters
    so far; returns the new nc.

    rows (K,), cols (K,): the Hungarian assignment of clusters to the detections on the gate
    admissible (nc, m); its admissible pairs are the matches (`split_assignment`), a match adds
    the detection's information to its cluster (a cluster gets at most one detection per node),
    the unmatched detections open clusters nc, nc + 1, ... in row order; cid[a + j] is set for
    every detection. Then every cluster's estimate

        C = (sum_i C_i^-1)^-1,   p = C sum_i C_i^-1 p_i.
    """
    m = admissible.shape[1]
    pairs = np.empty((rows.shape[0], 2), np.int64)
    free_r = np.empty(admissible.shape[0], np.bool_)
    free_c = np.empty(m, np.bool_)
    k = split_assignment(rows, cols, admissible, pairs, free_r, free_c)
    for t in range(k):
        r, n = pairs[t, 0], a + pairs[t, 1]
        cid[n] = r
        for i in range(2):
            c_infop[r, i] += infop[n, i]
            for j in range(2):
                c_info[r, i, j] += info[n, i, j]
    for j in range(m):
        if not free_c[j]:
            continue
        n = a + j
        cid[n] = nc
        c_cls[nc] = cls[n]
        for i in range(2):
            c_infop[nc, i] = infop[n, i]
            for q in range(2):
                c_info[nc, i, q] = info[n, i, q]
        nc += 1
    for r in range(nc):
        _inv2(c_info[r], c_cov[r])
        _matvec2(c_cov[r], c_infop[r], c_pos[r])
    return nc


@njit(f"int64({_F8_2}, {_F8_3}, {_I8_1}, {_I8_1}, int64, float64, float64, {_F8_3}, {_F8_2}, {_F8_3}, {_F8_2}, "
      f"{_I8_1}, {_F8_2}, {_F8_3}, {_I8_1}, {_I8_1})", cache=True)
def merge_disjoint_nodes(pos, cov, cls, offs, k, gate_chi2, gate_m, info, infop, c_info, c_infop, c_cls, c_pos,
                         c_cov, cid, nc):  # pragma: no cover - compiled
    """`association.cluster_rows`' node loop from node k on, for as long as it needs no assignment:
    node by node (offs (K + 1,) its rows), the gate of its detections against the nc[0] clusters so
    far (`_gate`: the costs only matter to an assignment); when the admissible pairs are disjoint
    (`disjoint_pairs`, always for the first clusters) they are the matches and `merge_node` merges
    the node. Returns the first node whose admissible pairs are not disjoint (K: all merged); nc (1,)
    is updated in place.
    """
    K = offs.shape[0] - 1
    while k < K:
        a, b = offs[k], offs[k + 1]
        m, n0 = b - a, nc[0]
        if m > 0:
            adm = np.empty((n0, m), np.bool_)
            rows = np.empty(min(n0, m), np.int64)
            cols = np.empty(min(n0, m), np.int64)
            kk = 0
            if n0 > 0:
                _gate(c_pos[:n0], c_cov[:n0], c_cls[:n0], pos[a:b], cov[a:b], cls[a:b], gate_chi2, gate_m, adm)
                kk = disjoint_pairs(adm, rows, cols)
                if kk < 0:
                    return k
            nc[0] = merge_node(rows[:kk], cols[:kk], adm, a, info, infop, cls, c_info, c_infop, c_cls, c_pos, c_cov,
                               cid, n0)
        k += 1
    return k


@njit(f"void({_I8_1}, {_I8_1}, {_B_1}, int64, int64, {_I8_1}, {_I8_1}, {_I8_1}, {_I8_1}, {_B_1})", cache=True)
def frame_rows(n_persons, n_robots, has_views, person_cls, robot_cls, offs, cls, node, person,
               row_views):  # pragma: no cover - compiled
    """The row layout of K frames' detections, frame by frame its persons then its robots.

    n_persons (K,), n_robots (K,), has_views (K,) -> offs (K + 1,) first row of each frame,
    and per row (n,): cls (person_cls or robot_cls), node (its frame), person (its index among
    all frames' persons in frame order, -1 for robots), row_views (its frame sent views).
    """
    n, p = 0, 0
    for k in range(n_persons.shape[0]):
        offs[k] = n
        for i in range(n_persons[k] + n_robots[k]):
            is_p = i < n_persons[k]
            cls[n] = person_cls if is_p else robot_cls
            node[n] = k
            person[n] = p if is_p else -1
            row_views[n] = has_views[k]
            p += 1 if is_p else 0
            n += 1
    offs[n_persons.shape[0]] = n


@njit(f"int64({_F8_1}, {_F8_1}, {_F8_1}, {_I8_1}, {_I8_1}, {_B_1}, {_I8_1}, int64, {_F8_3}, {_B_2}, "
      f"{_F8_1}, {_F8_1}, {_F8_1}, {_F8_1}, {_I8_1}, {_F8_3}, {_B_2}, {_I8_1}, {_I8_1})", cache=True)
def cluster_table(yaw, yaw_var, person_score, person, cid, has_views, c_cls, person_cls, joints, joints_valid,
                  ws, wc, wsum, best, count, out_j, out_jv, mv_cluster, q_of):  # pragma: no cover - compiled
    """What `fusion.fuse_frames` takes from the clustering of its rows (n,) into N clusters (cid (n,),
    c_cls (N,)), before the multi-view MLE; returns Q, the number of clusters it fuses.

    Rows: yaw (n,), yaw_var (n,), person (n,) (`frame_rows`: index into the frames' persons, -1 for
    a robot), has_views (n,); persons (P,): person_score (P,), joints (P, 17, 3), joints_valid (P, 17).
    Per cluster (N,), the sums of the precision-weighted circular mean of the yaws, the best score
    (a robot row scores 1) and the size,

        w = 1 / yaw_var,  ws = sum w sin(yaw),  wc = sum w cos(yaw),  wsum = sum w,
        best = max score,  count = number of rows;

    the skeleton out_j (N, 17, 3), out_jv (N, 17) of a cluster of one person row: that person's,
    of any other cluster: zeros. The clusters of person_cls with several rows that all sent views
    are the ones the MLE fuses, in cluster order: fused person q is cluster mv_cluster[q] (Q,),
    and q_of (P,) is each person's fused person (-1: its cluster is not fused).
    """
    n, N = cid.shape[0], c_cls.shape[0]
    ws[:] = 0.0
    wc[:] = 0.0
    wsum[:] = 0.0
    best[:] = -np.inf
    count[:] = 0
    first = np.empty(N, np.int64)
    viewless = np.zeros(N, np.int64)
    for r in range(n - 1, -1, -1):
        first[cid[r]] = r
    for r in range(n):
        c = cid[r]
        w = 1.0 / yaw_var[r]
        ws[c] += w * math.sin(yaw[r])
        wc[c] += w * math.cos(yaw[r])
        wsum[c] += w
        best[c] = max(best[c], person_score[person[r]] if person[r] >= 0 else 1.0)
        count[c] += 1
        if not has_views[r]:
            viewless[c] += 1
    q_of_cluster = np.empty(N, np.int64)
    Q = 0
    for c in range(N):
        p = person[first[c]]
        single = count[c] == 1 and p >= 0
        for j in range(out_j.shape[1]):
            out_jv[c, j] = joints_valid[p, j] if single else False
            for i in range(3):
                out_j[c, j, i] = joints[p, j, i] if single else 0.0
        q_of_cluster[c] = -1
        if count[c] > 1 and c_cls[c] == person_cls and viewless[c] == 0:
            q_of_cluster[c] = Q
            mv_cluster[Q] = c
            Q += 1
    for r in range(n):
        if person[r] >= 0:
            q_of[person[r]] = q_of_cluster[cid[r]]
    return Q


@njit(f"void({_I8_1}, {_B_1}, {_F8_2}, {_F8_3}, {_B_2}, {_F8_1}, {_F8_1}, float64, boolean, {_F8_2}, {_F8_3}, "
      f"{_B_2}, {_F8_1}, {_F8_1}, {_F8_1})", cache=True)
def merge_multiview(mv_cluster, ok, position, joints, valid, yaw, yaw_var, yaw_floor_var, with_nodes, out_p, out_j,
                    out_jv, ws, wc, wsum):  # pragma: no cover - compiled
    """The multi-view MLE of Q fused persons into their clusters (`fusion.fuse_frames`).

    Fused person q (cluster c = mv_cluster[q] (Q,)) whose MLE is ok (Q,) gives the cluster its
    position (Q, 2) -> out_p (N, 2) and its skeleton joints (Q, 17, 3), valid (Q, 17) -> out_j,
    out_jv; its yaw (Q,), yaw_var (Q,), if finite with yaw_var > 0, enters the cluster's circular
    mean sums ws, wc, wsum (N,) (`cluster_table`) with w = 1 / (yaw_var + yaw_floor_var): added
    to the nodes' terms (with_nodes; as y + pi where (sin y, cos y) . (ws, wc) < 0 and wsum > 0:
    front/back flipped against the nodes' mean), or in place of them.
    """
    for q in range(mv_cluster.shape[0]):
        if not ok[q]:
            continue
        c = mv_cluster[q]
        out_p[c, 0] = position[q, 0]
        out_p[c, 1] = position[q, 1]
        for j in range(joints.shape[1]):
            out_jv[c, j] = valid[q, j]
            for i in range(3):
                out_j[c, j, i] = joints[q, j, i]
        y, v = yaw[q], yaw_var[q]
        if not (math.isfinite(y) and math.isfinite(v) and v > 0):
            continue
        w = 1.0 / (v + yaw_floor_var)
        if with_nodes:
            # one frame's skeleton may face backwards (a view with left and right swapped): where
            # it is more than 90 deg from the nodes' (temporally filtered) mean, it counts as y + pi
            if wsum[c] > 0.0 and math.sin(y) * ws[c] + math.cos(y) * wc[c] < 0.0:
                y = y + math.pi
            ws[c] += w * math.sin(y)
            wc[c] += w * math.cos(y)
            wsum[c] += w
        else:
            ws[c] = w * math.sin(y)
            wc[c] = w * math.cos(y)
            wsum[c] = w


@njit(f"void({_F8_1}, {_F8_1}, float64, {_F8_1}, {_B_1})", cache=True, error_model="numpy")
def cluster_yaws(yaw, wsum, yaw_var_max, yaw_var, yaw_valid):  # pragma: no cover - compiled
    """The precision-weighted circular mean of each cluster's yaws from its sums (`cluster_table`):
    yaw (N,) = atan2(ws, wc) on entry (numpy's arctan2, computed by the caller), wrapped in place
    to (-pi, pi] in place (`schemas.geometry.wrap_angle`); from
    wsum (N,): yaw_var (N,) = 1 / wsum where finite and > 0, else 1, and yaw_valid (N,) =
    1 / wsum finite and <= yaw_var_max.
    """
    for c in range(yaw.shape[0]):
        yaw[c] = wrap_angle(yaw[c])
        v = 1.0 / wsum[c]
        yaw_valid[c] = math.isfinite(v) and v <= yaw_var_max
        yaw_var[c] = v if math.isfinite(v) and v > 0 else 1.0


@njit(f"boolean({_I8_1}, {_F8_3}, {_F8_1}, {_F8_1}, float64, float64, {_F8_3}, {_F8_1}, {_F8_2}, {_F8_2})",
      cache=True)
def member_means(q_of, joints, stature, bone_ratio, sigma_frac, sigma_min, init, mean_stature, bone_lengths,
                 bone_sigma):  # pragma: no cover - compiled
    """Mean skeleton and stature of the members of each fused person, and the bone lengths and
    their sds of that stature (`fusion.multiview_refine`).

    q_of (P,) fused person of each node person (-1: none), joints (P, 17, 3), stature (P,) ->
    init (Q, 17, 3) = sum joints / max(count, 1), mean_stature (Q,) = sum stature / max(count, 1),
    summed in row order; with bone_ratio (B,) (`anthropometry.BONE_RATIO`), as
    `anthropometry.bone_lengths_from_stature` and `bone_sigma` do it:

        bone_lengths (Q, B) = mean_stature ratio,  bone_sigma (Q, B) = max(sigma_min, sigma_frac bone_lengths).

    Returns whether every mean stature is finite and > 0 (the condition of
    `bone_lengths_from_stature`).
    """
    Q = init.shape[0]
    cnt = np.zeros(Q)
    init[:] = 0.0
    mean_stature[:] = 0.0
    for p in range(q_of.shape[0]):
        q = q_of[p]
        if q < 0:
            continue
        for j in range(joints.shape[1]):
            for i in range(3):
                init[q, j, i] += joints[p, j, i]
        mean_stature[q] += stature[p]
        cnt[q] += 1.0
    ok = True
    for q in range(Q):
        c = max(cnt[q], 1.0)
        for j in range(init.shape[1]):
            for i in range(3):
                init[q, j, i] /= c
        mean_stature[q] /= c
        s = mean_stature[q]
        ok = ok and math.isfinite(s) and s > 0
        for b in range(bone_ratio.shape[0]):
            bone_lengths[q, b] = s * bone_ratio[b]
            bone_sigma[q, b] = max(sigma_min, sigma_frac * bone_lengths[q, b])
    return ok


@njit(f"void({_F8_3}, boolean, {_F8_3}, {_F8_2}, int64, int64, {_B_1}, {_F8_2}, {_F8_1}, {_F8_1})", cache=True)
def skeleton_poses(joints, has_cov, torso_cov, F_map, hip_l, hip_r, finite, position, yaw,
                   yaw_var):  # pragma: no cover - compiled
    """Planar pose of Q fused complete skeletons (`fusion.multiview_refine`; numpy reference:
    the hip midpoint and `edge_node.pose.yaw.yaw_of_map` with L = F_map for every person).

    joints (Q, 17, 3), torso_cov Cov_F (Q, 2, 2) if has_cov, F_map (2, 51) the torso vector's
    map (`yaw.ALL_VALID_MAP`), hip joints hip_l, hip_r -> finite (Q,) (every joint and, with
    has_cov, every Cov_F entry finite), position (Q, 2), yaw (Q,), yaw_var (Q,). Per person,
    x = joints flattened:

        position = (x_hip_l + x_hip_r)_xy / 2,  F = F_map x,  usable = |F|^2 > 1e-6,
        yaw = arg(exp(i atan2(F_y, F_x))) (0 if not usable),  g = (-F_y, F_x) / max(|F|^2, 1e-12),
        yaw_var = clip(g^T Cov_F g, 1e-6, pi^2) (without has_cov: 0.15^2; pi^2 if not usable).

    A person that is not finite gets what its skeleton zeroed gives: position 0, yaw 0, yaw_var pi^2.
    """
    for q in range(joints.shape[0]):
        ok = True
        f0 = 0.0
        f1 = 0.0
        for j in range(joints.shape[1]):
            for i in range(3):
                x = joints[q, j, i]
                ok = ok and math.isfinite(x)
                f0 += F_map[0, 3 * j + i] * x
                f1 += F_map[1, 3 * j + i] * x
        C = torso_cov[q]
        if has_cov:
            for i in range(2):
                for k in range(2):
                    ok = ok and math.isfinite(C[i, k])
        finite[q] = ok
        if ok:
            position[q, 0] = 0.5 * (joints[q, hip_l, 0] + joints[q, hip_r, 0])
            position[q, 1] = 0.5 * (joints[q, hip_l, 1] + joints[q, hip_r, 1])
        else:
            position[q, 0] = 0.0
            position[q, 1] = 0.0
        n2 = f0 * f0 + f1 * f1
        if not ok or not n2 > 1e-6:
            yaw[q] = 0.0
            yaw_var[q] = math.pi**2
            continue
        y = math.atan2(f1, f0)
        yaw[q] = math.atan2(math.sin(y), math.cos(y))
        if has_cov:
            s = max(n2, 1e-12)
            g0, g1 = -f1 / s, f0 / s
            v = g0 * (C[0, 0] * g0 + C[0, 1] * g1) + g1 * (C[1, 0] * g0 + C[1, 1] * g1)
            v = min(max(v, 1e-6), math.pi**2)
        else:
            v = 0.15**2
        yaw_var[q] = v
