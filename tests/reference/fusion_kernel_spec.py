"""Numpy specification of `central_layer.fusion_kernel`: the detections' rows (`detection_rows`,
`floor_cov`), the gated pair costs (`gated_costs`), the cross-node clustering (`information`,
`merge_node`, driven by `association.cluster_rows`: the same node-by-node merge with array
operations; `split_assignment`), the rows' layout (`frame_rows`), the disjoint-pair shortcuts
(`disjoint_pairs`, `disjoint_track_pairs`), the clusters' sums and selections (`cluster_table`),
the multi-view MLE's merge (`merge_multiview`), the clusters' yaws (`cluster_yaws`), the fused
persons' member means (`member_means`) and the fused skeletons' poses (`skeleton_poses`).
Test-only.
"""

from __future__ import annotations

import numpy as np

from central_layer.association import Clusters, gated_assignment, mahalanobis_cost
from edge_node.pose.yaw import yaw_of_map
from schemas import geometry


def inv2(C: np.ndarray) -> np.ndarray:
    """Inverse of 2x2 matrices C (..., 2, 2): [[d, -b], [-c, a]] / (a d - b c)."""
    a, b, c, d = C[..., 0, 0], C[..., 0, 1], C[..., 1, 0], C[..., 1, 1]
    det = a * d - b * c
    out = np.empty_like(C)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = d / det, -b / det, -c / det, a / det
    return out


def cluster_rows(pos: np.ndarray, cov: np.ndarray, cls: np.ndarray, offs: np.ndarray, *,
                 gate_chi2: float, gate_m: float) -> Clusters:
    """`association.cluster_rows` in numpy: nodes merged one at a time, the node's detections
    assigned to the clusters so far by `association.gated_assignment` on the costs
    d^2 + log det S of `association.mahalanobis_cost` (gated by chi2, distance and class),
    each cluster the information-weighted mean C = (sum C_i^-1)^-1, p = C sum C_i^-1 p_i."""
    pos, cov, cls = np.asarray(pos, float), np.asarray(cov, float), np.asarray(cls)
    n = pos.shape[0]
    info = inv2(cov)
    infop = np.einsum("nij,nj->ni", info, pos)
    c_info, c_infop, c_cls = np.zeros((0, 2, 2)), np.zeros((0, 2)), np.zeros(0, cls.dtype)
    c_pos, c_cov = np.zeros((0, 2)), np.zeros((0, 2, 2))
    cid = np.full(n, -1, np.int64)
    for k in range(len(offs) - 1):
        a, b = int(offs[k]), int(offs[k + 1])
        if a == b:
            continue
        new = np.arange(b - a)
        if c_cls.size:
            d2, logdet = mahalanobis_cost(c_pos, c_cov, pos[a:b], cov[a:b])
            dx = c_pos[:, None, :] - pos[None, a:b, :]
            adm = (d2 <= gate_chi2) & (np.hypot(dx[..., 0], dx[..., 1]) <= gate_m) & (c_cls[:, None] == cls[None, a:b])
            asg = gated_assignment(d2 + logdet, adm)
            r, j, new = asg.pairs[:, 0], asg.pairs[:, 1], asg.unmatched_cols
            cid[a + j] = r
            c_info[r] += info[a + j]
            c_infop[r] += infop[a + j]
        cid[a + new] = c_cls.size + np.arange(new.size)
        c_info = np.concatenate([c_info, info[a + new]])
        c_infop = np.concatenate([c_infop, infop[a + new]])
        c_cls = np.concatenate([c_cls, cls[a + new]])
        c_cov = inv2(c_info)
        c_pos = np.einsum("nij,nj->ni", c_cov, c_infop)
    return Clusters(cid, c_pos, c_cov, c_cls)


def gated_costs(pa, Ca, cls_a, pb, Cb, cls_b, gate_chi2: float, gate_m: float):
    """(cost (N, M), admissible (N, M)) of `fusion_kernel.gated_costs`: cost = d^2 + log det S of
    `association.mahalanobis_cost` (S = C_a + C_b, det floored), admissible where d^2 <= gate_chi2,
    |p_a - p_b| <= gate_m and the classes are equal."""
    d2, logdet = mahalanobis_cost(pa, Ca, pb, Cb)
    dist = np.hypot(pa[:, None, 0] - pb[None, :, 0], pa[:, None, 1] - pb[None, :, 1])
    return d2 + logdet, (d2 <= gate_chi2) & (dist <= gate_m) & (cls_a[:, None] == cls_b[None, :])


def floor_cov(C: np.ndarray, sigma: float) -> np.ndarray:
    """Symmetrise and add sigma^2 I: C' = (C + C^T) / 2 + sigma^2 I (..., k, k), the noise floor
    (m^2) that keeps the detections' covariances positive definite."""
    C = 0.5 * (C + np.swapaxes(C, -1, -2))
    return C + (sigma**2) * np.eye(C.shape[-1])


def detection_rows(pose, pose_cov, floor_var: float, yaw_floor_var: float):
    """(pos (n, 2), cov (n, 2, 2), yaw (n,), yaw_var (n,)) of node detections pose (n, 3) [x, y, yaw],
    pose_cov (n, 3, 3) (`fusion_kernel.detection_rows`): cov = floor_cov(C_xy, sqrt(floor_var)),
    yaw_var = C_yaw,yaw + yaw_floor_var."""
    C = 0.5 * (pose_cov[:, :2, :2] + np.swapaxes(pose_cov[:, :2, :2], -1, -2)) + floor_var * np.eye(2)
    return pose[:, :2].copy(), C, pose[:, 2].copy(), pose_cov[:, 2, 2] + yaw_floor_var


def skeleton_poses(joints, has_cov: bool, torso_cov, F_map, hip_l: int, hip_r: int):
    """(finite (Q,), position (Q, 2), yaw (Q,), yaw_var (Q,)) of fused skeletons joints (Q, 17, 3)
    with torso-map covariances torso_cov (Q, 2, 2) (`fusion_kernel.skeleton_poses`): a skeleton is
    finite if its joints (and, with has_cov, its covariance) are; a non-finite one counts as the
    zero skeleton (covariance 1); position = the hip midpoint, yaw and its variance
    `edge_node.pose.yaw.yaw_of_map` of the map F_map (r, 51) of every person."""
    fin = np.isfinite(joints).all(axis=(1, 2))
    if has_cov:
        fin &= np.isfinite(torso_cov).all(axis=(1, 2))
    zj = np.where(fin[:, None, None], joints, 0.0)
    L = np.repeat(np.asarray(F_map)[None], joints.shape[0], 0)
    yaw, var = yaw_of_map(L, zj, np.where(fin[:, None, None], torso_cov, 1.0) if has_cov else None)
    return fin, 0.5 * (zj[:, hip_l, :2] + zj[:, hip_r, :2]), yaw, var


def frame_rows(n_persons, n_robots, has_views, person_cls: int, robot_cls: int):
    """The row layout of K frames (`fusion_kernel.frame_rows`): frame by frame its persons, then
    its robots -> offs (K + 1,) the first row of each frame, and per row: cls, node (its frame),
    person (its index among all persons in frame order, -1 for robots), row_views (its frame's)."""
    n_persons, n_robots = np.asarray(n_persons, np.int64), np.asarray(n_robots, np.int64)
    size = n_persons + n_robots
    offs = np.concatenate([[0], np.cumsum(size)]).astype(np.int64)
    node = np.repeat(np.arange(size.size), size)
    is_p = np.arange(offs[-1]) - offs[node] < n_persons[node]
    person = np.where(is_p, np.cumsum(is_p) - 1, -1)
    return offs, np.where(is_p, person_cls, robot_cls), node, person, np.asarray(has_views, bool)[node]


def disjoint_pairs(admissible):
    """(k, rows (k,), cols (k,)) of the admissible entries of admissible (N, M) in row-major order if
    no row and no column has two, else (-1, ...) (`fusion_kernel.disjoint_pairs`)."""
    r, c = np.nonzero(admissible)
    disjoint = np.all(admissible.sum(axis=1) <= 1) and np.all(admissible.sum(axis=0) <= 1)
    return (r.size if disjoint else -1), r, c


def cluster_yaws(yaw, wsum, yaw_var_max: float):
    """(yaw (N,), yaw_var (N,), yaw_valid (N,)) of the clusters' circular means
    (`fusion_kernel.cluster_yaws`): yaw = atan2(ws, wc) (given) wrapped by the house's one wrap
    (`schemas.geometry.wrap_angle`); v = 1 / wsum: yaw_var = v where finite and > 0, else 1; valid
    where v is finite and <= yaw_var_max."""
    with np.errstate(divide="ignore"):
        v = 1.0 / wsum
    return (geometry.wrap_angle(np.asarray(yaw, dtype=float)), np.where(np.isfinite(v) & (v > 0), v, 1.0),
            np.isfinite(v) & (v <= yaw_var_max))


def member_means(q_of, joints, stature, bone_ratio, sigma_frac: float, sigma_min: float, n_fused: int):
    """(ok, init (Q, 17, 3), mean_stature (Q,), bone_lengths (Q, B), bone_sigma (Q, B)) of the fused
    persons' members (`fusion_kernel.member_means`): means of the members' joints and statures
    (a person without members: zeros), bone lengths = mean stature x bone_ratio, their sds
    max(sigma_min, sigma_frac x length); ok: every mean stature finite and > 0."""
    q_of = np.asarray(q_of)
    onehot = (q_of[None, :] == np.arange(n_fused)[:, None]).astype(float)  # (Q, P)
    cnt = np.maximum(onehot.sum(axis=1), 1.0)
    init = np.einsum("qp,pjk->qjk", onehot, joints) / cnt[:, None, None]
    st = onehot @ stature / cnt
    bl = st[:, None] * np.asarray(bone_ratio)[None]
    return bool(np.all(np.isfinite(st) & (st > 0))), init, st, bl, np.maximum(sigma_min, sigma_frac * bl)


def cluster_table(yaw, yaw_var, person_score, person, cid, has_views, c_cls, person_cls: int, joints, joints_valid):
    """(Q, ws, wc, wsum, best, count (N,), out_j (N, 17, 3), out_jv (N, 17), mv_cluster (Q,), q_of (P,))
    of rows (n,) clustered into N clusters (`fusion_kernel.cluster_table`), every cluster non-empty:
    w = 1 / yaw_var, ws = sum w sin(yaw), wc = sum w cos(yaw), wsum = sum w, best = max score (a
    robot row, person -1, scores 1), count = rows; a one-person cluster's skeleton, else zeros; the
    fused clusters (person_cls, several rows, all with views) in cluster order, and each person's
    fused person (-1: none)."""
    n, N = cid.shape[0], c_cls.shape[0]
    onehot = np.zeros((N, n))
    onehot[cid, np.arange(n)] = 1.0
    w = 1.0 / yaw_var
    is_p = person >= 0
    score = np.ones(n)
    score[is_p] = person_score[person[is_p]]
    best = np.array([score[cid == c].max() for c in range(N)])
    count = onehot.sum(axis=1).astype(np.int64)
    first = np.array([np.flatnonzero(cid == c)[0] for c in range(N)], np.int64)
    single = np.flatnonzero((count == 1) & is_p[first])
    out_j, out_jv = np.zeros((N,) + joints.shape[1:]), np.zeros((N, joints_valid.shape[1]), bool)
    out_j[single], out_jv[single] = joints[person[first[single]]], joints_valid[person[first[single]]]
    mv = np.flatnonzero((count > 1) & (c_cls == person_cls) & (onehot @ ~np.asarray(has_views, bool) == 0))
    q_of_cluster = np.full(N, -1, np.int64)
    q_of_cluster[mv] = np.arange(mv.size)
    q_of = np.full(int(person_score.shape[0]), -1, np.int64)
    q_of[person[is_p]] = q_of_cluster[cid[is_p]]
    return (mv.size, onehot @ (w * np.sin(yaw)), onehot @ (w * np.cos(yaw)), onehot @ w, best, count, out_j, out_jv,
            mv, q_of)


def merge_multiview(mv_cluster, ok, position, joints, valid, yaw, yaw_var, yaw_floor_var: float, with_nodes: bool,
                    out_p, out_j, out_jv, ws, wc, wsum):
    """New (out_p, out_j, out_jv, ws, wc, wsum) after the multi-view MLE of the fused persons
    (`fusion_kernel.merge_multiview`): where ok, fused person q gives cluster mv_cluster[q] its
    position and skeleton; its yaw, if finite with yaw_var > 0, enters the circular-mean sums with
    w = 1 / (yaw_var + yaw_floor_var), added to the nodes' (with_nodes; as y + pi where
    wsum > 0 and (sin y, cos y) . (ws, wc) < 0) or in place of them."""
    out_p, out_j, out_jv, ws, wc, wsum = (np.array(a, copy=True) for a in (out_p, out_j, out_jv, ws, wc, wsum))
    q = np.flatnonzero(ok)
    c = mv_cluster[q]
    out_p[c], out_j[c], out_jv[c] = position[q], joints[q], valid[q]
    ym, yvm = yaw[q], yaw_var[q]
    good = np.isfinite(ym) & np.isfinite(yvm) & (yvm > 0)
    c, ym, wm = c[good], ym[good], 1.0 / (yvm[good] + yaw_floor_var)
    if with_nodes:
        flip = (wsum[c] > 0) & (np.sin(ym) * ws[c] + np.cos(ym) * wc[c] < 0)
        ym = np.where(flip, ym + np.pi, ym)
        ws[c] += wm * np.sin(ym)
        wc[c] += wm * np.cos(ym)
        wsum[c] += wm
    else:
        ws[c], wc[c], wsum[c] = wm * np.sin(ym), wm * np.cos(ym), wm
    return out_p, out_j, out_jv, ws, wc, wsum


def split_assignment(rows, cols, admissible):
    """(k, pairs (k, 2), free_r (N,), free_c (M,)) of a full assignment rows (K,), cols (K,) on
    admissible (N, M) (`fusion_kernel.split_assignment`): its admissible pairs in the given order,
    and the rows and columns no admissible pair matched."""
    keep = admissible[rows, cols]
    free_r, free_c = np.ones(admissible.shape[0], bool), np.ones(admissible.shape[1], bool)
    free_r[rows[keep]] = False
    free_c[cols[keep]] = False
    return int(keep.sum()), np.column_stack([rows[keep], cols[keep]]), free_r, free_c


def disjoint_track_pairs(x, P, pos, cov, cls, c: int, gate_chi2: float):
    """`disjoint_pairs` of the gate of tracks x (K, n), P (K, n, n) against the detections of class c
    (`fusion_kernel.disjoint_track_pairs`): pair (i, d) admissible if cls[d] == c and
    d^2 <= gate_chi2 (`association.mahalanobis_cost` of the tracks' positions; no distance gate)."""
    d2, _ = mahalanobis_cost(x[:, :2], P[:, :2, :2], pos, cov)
    return disjoint_pairs((d2 <= gate_chi2) & (cls == c)[None, :])


def info_fuse(p: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Information-weighted fusion of K estimates p (K, 2), C (K, 2, 2) -> (2,), (2, 2)."""
    info = np.linalg.inv(C)
    Cf = np.linalg.inv(info.sum(axis=0))
    return Cf @ np.einsum("kij,kj->i", info, p), Cf


# Jitter added to each covariance before it is inverted (m^2): keeps a singular one invertible.
_COV_JITTER_M2 = 1e-9


def combine_gaussians(mean: np.ndarray, cov: np.ndarray, valid: np.ndarray):
    """Merge K Gaussian constraints per joint: mean (K, 17, 3), cov (K, 17, 3, 3), valid (K, 17).

    Lambda = sum_k valid_k Sigma_k^-1, mu = Lambda^-1 sum_k valid_k Sigma_k^-1 mu_k.
    Returns mean (17, 3), cov (17, 3, 3), valid (17,) (identity cov, zero mean where invalid).
    """
    eye = np.eye(3)
    info = np.linalg.inv(cov + _COV_JITTER_M2 * eye) * valid[..., None, None]
    L = info.sum(axis=0)
    v = valid.any(axis=0)
    L = np.where(v[:, None, None], L, eye)
    Cm = np.linalg.inv(L)
    mu = np.einsum("jab,jb->ja", Cm, np.einsum("kjab,kjb->ja", info, mean))
    mu = np.where(v[:, None], mu, 0.0)
    Cm = np.where(v[:, None, None], Cm, eye)
    return mu, Cm, v
