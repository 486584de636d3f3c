"""Cross-node fusion of one instant's node frames into tracker measurements.

Detections of the same object by several nodes (clustered by
`association.cluster_across_nodes`) are fused:

- people seen by several nodes: the multi-view MLE of the paper's eq. 7 over
  *every* view's raw per-joint Gaussians (all cameras of all nodes) plus the
  LiDAR joint constraints, solved by the edge node's solver
  (`edge_node.pose.mle.refine_poses`), then position and yaw from the fused
  skeleton (`edge_node.pose.yaw.torso_yaw`). The LiDAR terms of several nodes
  for one joint all enter the solver (`lidar_person`); it sums their quadratic
  forms, which is their exact merge (`combine_gaussians`: Lambda = sum_k
  Sigma_k^-1, mu = Lambda^-1 sum_k Sigma_k^-1 mu_k) up to a constant. The yaw is then fused with the nodes' own (temporally filtered) yaws
  (`FusionParams.yaw_with_nodes`).
- people seen by one node, robots, and any person whose MLE did not converge:
  the node's own estimate, or the information-weighted combination of the
  nodes' planar estimates, C = (sum C_k^-1)^-1, p = C sum C_k^-1 p_k, and the
  precision-weighted circular mean of the yaws.

All clusters are fused at once: each detection is a row with its cluster index,
the per-cluster sums are one (clusters x detections) one-hot product.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from central_layer.association import cluster_across_nodes, inv2
from central_layer.ekf import wrap_angle
from central_layer.frames import PERSON, ROBOT, Detections, Member, NodeFrame
from schemas.skeleton import L_HIP, NUM_JOINTS as J, R_HIP


@dataclass(frozen=True)
class FusionParams:
    """Parameters of cross-node fusion (gates from [tracker], solver settings from [perception.mle])."""

    gate_chi2: float = 13.8
    gate_m: float = 0.8
    pos_sigma_floor_m: float = 0.04
    yaw_sigma_floor_rad: float = 0.08
    yaw_sigma_max_rad: float = 1.0
    multiview: bool = True  # False: information-weighted planar fusion only
    use_lidar: bool = True
    # also fuse the nodes' own yaws (each node filters its torso yaw over time with the
    # walking direction, information a single-frame MLE lacks); precision-weighted
    # circular mean (the torso information is then counted twice: the mean is sound,
    # the variance optimistic, and the tracker's yaw noise floor bounds it)
    yaw_with_nodes: bool = True
    bone_sigma_frac: float = 0.05
    bone_sigma_min_m: float = 0.015
    max_iter: int = 50
    tol: float = 1e-9
    unobserved_sigma_m: float = 0.5

    @classmethod
    def from_mle(cls, mle, **kw) -> "FusionParams":
        """Take the solver settings from a `schemas.config.perception.MLEConfig`."""
        return cls(
            bone_sigma_frac=mle.bone_sigma_frac,
            bone_sigma_min_m=mle.bone_sigma_min_m,
            max_iter=mle.max_iter,
            tol=mle.tol,
            unobserved_sigma_m=mle.unobserved_sigma_m,
            **kw,
        )


def _floor_cov(C: np.ndarray, sigma: float) -> np.ndarray:
    """Symmetrise and add sigma^2 I: a noise floor (m^2) that keeps covariances positive definite."""
    C = 0.5 * (C + np.swapaxes(C, -1, -2))
    return C + (sigma**2) * np.eye(C.shape[-1])


def info_fuse(p: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Information-weighted fusion of K estimates p (K, 2), C (K, 2, 2) -> (2,), (2, 2)."""
    info = np.linalg.inv(C)
    Cf = np.linalg.inv(info.sum(axis=0))
    return Cf @ np.einsum("kij,kj->i", info, p), Cf


def circular_fuse(yaw: np.ndarray, var: np.ndarray) -> tuple[float, float]:
    """Precision-weighted circular mean of angles yaw (K,) with variances var (K,)."""
    w = 1.0 / var
    m = float(np.arctan2((w * np.sin(yaw)).sum(), (w * np.cos(yaw)).sum()))
    return float(wrap_angle(m)), float(1.0 / w.sum())


try:  # import the edge solver with this module: its compiled kernels load at process start
    import edge_node.pose.mle as _edge_mle  # noqa: F401
except ImportError:  # pragma: no cover - depends on the edge package being installed
    _edge_mle = None


def _edge_solver():
    try:
        from edge_node.pose.mle import refine_poses
    except ImportError as exc:  # pragma: no cover - depends on the edge package being installed
        raise ImportError(
            "multi-view fusion needs edge_node.pose.mle.refine_poses (the edge node's pose solver); "
            "install the edge package or set FusionParams(multiview=False)"
        ) from exc
    return refine_poses


def _edge_yaw():
    from edge_node.pose.yaw import torso_yaw

    return torso_yaw


def _edge_bones():
    from edge_node.pose.anthropometry import bone_lengths_from_stature, bone_sigma

    return bone_lengths_from_stature, bone_sigma


def combine_gaussians(mean: np.ndarray, cov: np.ndarray, valid: np.ndarray):
    """Merge K Gaussian constraints per joint: mean (K, 17, 3), cov (K, 17, 3, 3), valid (K, 17).

    Lambda = sum_k valid_k Sigma_k^-1, mu = Lambda^-1 sum_k valid_k Sigma_k^-1 mu_k.
    Returns mean (17, 3), cov (17, 3, 3), valid (17,) (identity cov, zero mean where invalid).
    """
    eye = np.eye(3)
    info = np.linalg.inv(cov + 1e-9 * eye) * valid[..., None, None]
    L = info.sum(axis=0)
    v = valid.any(axis=0)
    L = np.where(v[:, None, None], L, eye)
    Cm = np.linalg.inv(L)
    mu = np.einsum("jab,jb->ja", Cm, np.einsum("kjab,kjb->ja", info, mean))
    mu = np.where(v[:, None], mu, 0.0)
    Cm = np.where(v[:, None, None], Cm, eye)
    return mu, Cm, v


@dataclass(frozen=True)
class MultiviewResult:
    """Fused skeletons of Q people: joints (Q, 17, 3), valid (Q, 17), ok (Q,) converged,
    position (Q, 2) hip midpoint, position_cov (Q, 2, 2), yaw (Q,), yaw_var (Q,)."""

    joints: np.ndarray
    valid: np.ndarray
    ok: np.ndarray
    position: np.ndarray
    position_cov: np.ndarray
    yaw: np.ndarray
    yaw_var: np.ndarray


def multiview_refine(
    frames: list[NodeFrame],
    persons: list[list[tuple[int, int]]],
    params: FusionParams,
    solver: Callable | None = None,
) -> MultiviewResult:
    """Multi-view MLE (eq. 7) of Q persons seen by several nodes.

    persons: per fused person the (frame index, person index) members. All
    their views enter the solver as they are, and so do all their LiDAR
    constraint sets (`lidar_person`: the solver sums every set's quadratic form
    per joint, the exact merge of `combine_gaussians` without forming it). The
    start is the members' refined skeletons averaged joint by joint (a warm
    start next to the optimum), the bone lengths come from the members' mean
    stature. Position = hip midpoint with its covariance from the solver's
    Laplace covariance, yaw and its variance from the torso (`torso_yaw`), as
    on the edge node. Gathered frame by frame (one pass per node, not per member).
    """
    Q = len(persons)
    solver = solver or _edge_solver()
    # member table: frame mk[n], person mi[n] of that frame, fused person mq[n]
    mk = np.array([k for mem in persons for k, _ in mem], np.int64)
    mi = np.array([i for mem in persons for _, i in mem], np.int64)
    mq = np.repeat(np.arange(Q), [len(mem) for mem in persons])
    vm, vc, vv, vp = [], [], [], []
    lm, lc, lv, lp = [], [], [], []
    jsum = np.zeros((Q, J, 3))
    cnt = np.zeros(Q)
    st_sum = np.zeros(Q)
    for k in np.unique(mk):
        f = frames[k]
        sel = mk == k
        fi, fq = mi[sel], mq[sel]
        q_of = np.full(f.n_persons, -1, np.int64)  # fused person of each of the frame's persons
        q_of[fi] = fq
        vq = q_of[f.view_person]
        keep = vq >= 0
        if keep.all():  # every view of the frame is used (the common case): no copies
            vm.append(f.view_mean)
            vc.append(f.view_cov)
            vv.append(f.view_valid)
            vp.append(vq)
        else:
            vm.append(f.view_mean[keep])
            vc.append(f.view_cov[keep])
            vv.append(f.view_valid[keep])
            vp.append(vq[keep])
        if params.use_lidar and f.lidar_valid is not None:
            has = f.lidar_valid[fi].any(axis=1)
            lm.append(f.lidar_mean[fi[has]])
            lc.append(f.lidar_cov[fi[has]])
            lv.append(f.lidar_valid[fi[has]])
            lp.append(fq[has])
        # start = mean of the members' skeletons, stature = mean of theirs (a person is once per frame)
        jsum[fq] += f.joints[fi]
        cnt[fq] += 1.0
        st_sum[fq] += f.stature[fi]
    init = jsum / np.maximum(cnt, 1.0)[:, None, None]
    stature = st_sum / np.maximum(cnt, 1.0)
    lengths_of, sigma_of = _edge_bones()
    bone_lengths = lengths_of(stature)
    bone_sigma = sigma_of(bone_lengths, params.bone_sigma_frac, params.bone_sigma_min_m)
    n_l = sum(a.shape[0] for a in lp)
    lidar = {}
    if n_l:
        lidar = dict(lidar_person=np.concatenate(lp))
        l_args = (np.concatenate(lm), np.concatenate(lc), np.concatenate(lv))
    else:
        l_args = (None, None, None)
    res = solver(
        np.concatenate(vm),
        np.concatenate(vc),
        np.concatenate(vv),
        np.concatenate(vp),
        Q,
        *l_args,
        bone_lengths,
        bone_sigma,
        init,
        max_iter=params.max_iter,
        tol=params.tol,
        unobserved_sigma=params.unobserved_sigma_m,
        **lidar,
    )
    joints = np.asarray(res.joints, float)
    valid = np.asarray(res.valid, bool)
    cov = getattr(res, "covariance", None)
    finite = np.isfinite(joints.reshape(Q, -1)).all(axis=1)
    if cov is not None:
        cov = np.asarray(cov, float)
        finite &= np.isfinite(cov.reshape(Q, -1)).all(axis=1)
    ok = np.asarray(res.converged, bool) & finite
    if not finite.all():  # never pass NaN / inf on: zero joints, identity covariance
        joints = np.where(finite[:, None, None], joints, 0.0)
        if cov is not None:
            cov = np.where(finite[:, None, None], cov, np.eye(3 * J))
    # position = hip midpoint:  p = (x_L + x_R) / 2,  C = (C_LL + C_RR + C_LR + C_RL) / 4
    position = 0.5 * (joints[:, L_HIP, :2] + joints[:, R_HIP, :2])
    if cov is not None:
        C = cov.reshape(Q, J, 3, J, 3)
        pc = 0.25 * (
            C[:, L_HIP, :2, L_HIP, :2] + C[:, R_HIP, :2, R_HIP, :2] + C[:, L_HIP, :2, R_HIP, :2] + C[:, R_HIP, :2, L_HIP, :2]
        )
        pc = 0.5 * (pc + np.swapaxes(pc, -1, -2))
    else:
        pc = None
    yaw, yaw_var = _edge_yaw()(joints, np.ones_like(valid), cov)
    if pc is None:
        pc = np.zeros((Q, 2, 2))
    return MultiviewResult(joints, valid, ok, position, pc, np.asarray(yaw, float), np.asarray(yaw_var, float))


def fuse_frames(
    frames: list[NodeFrame],
    stamps: list[float],
    params: FusionParams,
    solver: Callable | None = None,
) -> Detections:
    """Fuse frames of different nodes taken at (about) one instant into tracker measurements.

    frames: one per node; stamps: their corrected capture times (CL clock, s).
    The result's stamp is the mean of `stamps`.
    """
    t = float(np.mean(stamps)) if stamps else 0.0
    pos_l, cov_l, cls_l, yaw_l, yv_l, sc_l, kind = [], [], [], [], [], [], []
    floor = params.pos_sigma_floor_m
    for f in frames:
        P = f.n_persons
        R = int(f.robot_pose.shape[0])
        p = np.concatenate([f.pose[:, :2], f.robot_pose[:, :2]]).reshape(-1, 2)
        C = np.concatenate([f.pose_cov[:, :2, :2], f.robot_pose_cov[:, :2, :2]]).reshape(-1, 2, 2)
        pos_l.append(p)
        cov_l.append(_floor_cov(C, floor))
        cls_l.append(np.concatenate([np.full(P, PERSON), np.full(R, ROBOT)]).astype(np.uint8))
        yaw_l.append(np.concatenate([f.pose[:, 2], f.robot_pose[:, 2]]))
        yv_l.append(np.concatenate([f.pose_cov[:, 2, 2], f.robot_pose_cov[:, 2, 2]]) + params.yaw_sigma_floor_rad**2)
        sc_l.append(np.concatenate([f.score, np.ones(R)]))
        kind.append(P)
    clusters = cluster_across_nodes(pos_l, cov_l, cls_l, gate_chi2=params.gate_chi2, gate_m=params.gate_m)
    N = len(clusters)
    if N == 0:
        return Detections(t, np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.ones(0), np.zeros(0, bool),
                          np.zeros(0, np.uint8), np.zeros(0), (), np.zeros((0, J, 3)), np.zeros((0, J), bool))

    # multi-view MLE for people seen by several nodes that sent views
    mv_idx = [
        c
        for c, cl in enumerate(clusters)
        if len(cl) > 1
        and cls_l[cl[0][0]][cl[0][1]] == PERSON
        and all(frames[k].has_views for k, _ in cl)
    ]
    mv: MultiviewResult | None = None
    mv_row: dict[int, int] = {}
    if params.multiview and mv_idx:
        mv = multiview_refine(frames, [clusters[c] for c in mv_idx], params, solver)
        mv_row = {c: q for q, c in enumerate(mv_idx) if mv.ok[q]}

    # every detection of every frame as one row n (frame order), cid[n] its cluster
    pos, cov = np.concatenate(pos_l), np.concatenate(cov_l)
    yaw, yvar, score = np.concatenate(yaw_l), np.concatenate(yv_l), np.concatenate(sc_l)
    offs = np.cumsum([0] + [a.shape[0] for a in pos_l])
    cid = np.empty(pos.shape[0], np.int64)
    for c, cl in enumerate(clusters):
        for k, i in cl:
            cid[offs[k] + i] = c
    onehot = np.zeros((N, pos.shape[0]))  # (N clusters, detections)
    onehot[cid, np.arange(pos.shape[0])] = 1.0
    # information-weighted planar fusion per cluster: C = (sum C_k^-1)^-1, p = C sum C_k^-1 p_k
    info = inv2(cov)
    out_C = inv2((onehot @ info.reshape(-1, 4)).reshape(N, 2, 2))
    out_p = np.einsum("nij,nj->ni", out_C, onehot @ np.einsum("nij,nj->ni", info, pos))
    # precision-weighted circular mean of the yaws: atan2(sum w sin, sum w cos), var = 1 / sum w
    w = 1.0 / yvar
    ws, wc, wsum = onehot @ (w * np.sin(yaw)), onehot @ (w * np.cos(yaw)), onehot @ w
    out_sc = np.full(N, -np.inf)
    np.maximum.at(out_sc, cid, score)
    out_cls = np.concatenate(cls_l)[offs[[cl[0][0] for cl in clusters]] + [cl[0][1] for cl in clusters]]
    out_j = np.zeros((N, J, 3))
    out_jv = np.zeros((N, J), bool)
    if mv_row:
        c_mv = np.fromiter(mv_row.keys(), np.int64, len(mv_row))
        q_mv = np.fromiter(mv_row.values(), np.int64, len(mv_row))
        # the multi-view MLE skeleton gives position and yaw; the planar information fusion
        # bounds the covariance from below (the solver's Laplace covariance ignores the nodes'
        # modelling errors)
        out_p[c_mv] = mv.position[q_mv]
        out_j[c_mv], out_jv[c_mv] = mv.joints[q_mv], mv.valid[q_mv]
        ym, yvm = mv.yaw[q_mv], mv.yaw_var[q_mv]
        good = np.isfinite(ym) & np.isfinite(yvm) & (yvm > 0)
        c_mv, ym, wm = c_mv[good], ym[good], 1.0 / (yvm[good] + params.yaw_sigma_floor_rad**2)
        if params.yaw_with_nodes:  # the MLE yaw is one more term of the circular mean
            ws[c_mv] += wm * np.sin(ym)
            wc[c_mv] += wm * np.cos(ym)
            wsum[c_mv] += wm
        else:  # the MLE yaw alone
            ws[c_mv], wc[c_mv], wsum[c_mv] = wm * np.sin(ym), wm * np.cos(ym), wm
    out_yaw = np.asarray(wrap_angle(np.arctan2(ws, wc)), float)
    out_yv = 1.0 / wsum
    members = []
    for c, cl in enumerate(clusters):
        if len(cl) == 1 and c not in mv_row:
            k, i = cl[0]
            if frames[k].joints is not None and i < kind[k]:
                out_j[c], out_jv[c] = frames[k].joints[i], frames[k].joints_valid[i]
        members.append(tuple(Member(frames[k].node_id, float(stamps[k]), pos_l[k][i], cov_l[k][i]) for k, i in cl))
    yaw_valid = np.isfinite(out_yv) & (out_yv <= params.yaw_sigma_max_rad**2)
    out_yv = np.where(np.isfinite(out_yv) & (out_yv > 0), out_yv, 1.0)
    return Detections(t, out_p, out_C, out_yaw, out_yv, yaw_valid, out_cls, out_sc, tuple(members), out_j, out_jv)
