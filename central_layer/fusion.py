"""Cross-node fusion of one instant's node frames into tracker measurements.

Detections of the same object by several nodes (clustered by
`association.cluster_rows`) are fused:

- people seen by several nodes: the multi-view MLE of the paper's eq. 7 over
  *every* view's raw per-joint Gaussians (all cameras of all nodes) plus the
  LiDAR joint constraints, solved by the edge node's solver
  (`edge_node.pose.mle.refine_poses`), then position and yaw from the fused
  skeleton (`edge_node.pose.yaw.torso_yaw`). The LiDAR terms of several nodes
  for one joint all enter the solver (`lidar_person`); it sums their quadratic
  forms, which is their exact merge (`tests/reference/fusion_kernel_spec.combine_gaussians`: Lambda = sum_k
  Sigma_k^-1, mu = Lambda^-1 sum_k Sigma_k^-1 mu_k) up to a constant. The yaw is then fused with the nodes' own (temporally filtered) yaws
  (`FusionParams.yaw_with_nodes`).
- people seen by one node, robots, and any person whose MLE did not converge:
  the node's own estimate, or the information-weighted combination of the
  nodes' planar estimates, C = (sum C_k^-1)^-1, p = C sum C_k^-1 p_k, and the
  precision-weighted circular mean of the yaws.

All clusters are fused at once: each detection is a row with its cluster index;
the clustering leaves each cluster's information sums (its planar estimate), and
the per-cluster sums of yaws and scores are one pass over the rows, both in the
compiled kernels of `fusion_kernel` (a 4-node instant is a few hundred 2x2
operations: numpy would spend its time in call overhead); so are the selections
around the MLE (one node's skeleton, the clusters it fuses, its results into
them) and the circular means. The node detections behind each fused one
(`Detections.members`, for clock-offset estimation) are built only when read
(`frames.MemberTable`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from itertools import accumulate
from typing import Callable

import numpy as np

from central_layer import fusion_kernel as _kernel
from central_layer.association import cluster_rows
from central_layer.frames import PERSON, ROBOT, Detections, MemberTable, NodeFrame
from edge_node.pose.anthropometry import BONE_RATIO
from edge_node.pose.mle import refine_poses_checked
from edge_node.pose.yaw import ALL_VALID_MAP
from schemas.skeleton import L_HIP, NUM_JOINTS as J, R_HIP

# The edge node's constants in the kernels' layout (writeable float copies: the kernels take no
# read-only arrays): the torso vector's map of all joints (2, 51) (`yaw.ALL_VALID_MAP`) and the
# bone lengths in units of stature (B,) (`anthropometry.BONE_RATIO`).
_YAW_MAP = np.array(ALL_VALID_MAP, dtype=float)
_BONE_RATIO = np.array(BONE_RATIO, dtype=float)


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


@lru_cache(maxsize=64)
def _torso_maps(Q: int) -> np.ndarray:
    """`_YAW_MAP` for each of Q people (Q, 2, 51), the solver's cov_map (shared: only read)."""
    return np.repeat(_YAW_MAP[None], Q, 0)


@dataclass(frozen=True)
class MultiviewResult:
    """Fused skeletons of Q people: joints (Q, 17, 3), valid (Q, 17), ok (Q,) converged,
    position (Q, 2) hip midpoint, yaw (Q,), yaw_var (Q,)."""

    joints: np.ndarray
    valid: np.ndarray
    ok: np.ndarray
    position: np.ndarray
    yaw: np.ndarray
    yaw_var: np.ndarray


def multiview_refine(
    frames: list[NodeFrame],
    q_of: np.ndarray,
    n_fused: int,
    joints: np.ndarray,
    stature: np.ndarray,
    params: FusionParams,
    solver: Callable | None = None,
) -> MultiviewResult:
    """Multi-view MLE (eq. 7) of Q = n_fused persons seen by several nodes.

    The frames' persons in frame order are the rows p of q_of (P,) (their fused person, -1: not
    fused), joints (P, 17, 3) (their refined skeletons) and stature (P,). All views of the fused
    persons enter the solver as they are, and so do all their LiDAR constraint sets
    (`lidar_person`: the solver sums every set's quadratic form per joint, the exact merge of
    `combine_gaussians` of the spec without forming it). The start is the members' refined skeletons
    averaged joint by joint (a warm start next to the optimum), the bone lengths and their sds
    come from the members' mean stature (`fusion_kernel.member_means`, as
    `anthropometry.bone_lengths_from_stature` and `bone_sigma`). Position = hip midpoint, yaw and
    its variance from the torso and the solver's Laplace covariance (`torso_yaw`), as on the edge
    node; of that covariance the yaw needs only Cov_F = L Cov L^T (Q, 2, 2) of its torso vector
    F = L x (L (Q, 2, 51): `yaw_map` of all joints, the constant `ALL_VALID_MAP`), which the
    solver computes itself (`cov_map=L`: r = 2 solves instead of the 51 x 51 inverse). Every
    frame's views (and LiDAR sets) are gathered at once, not person by person. solver:
    `refine_poses` or a callable with its signature (default `refine_poses_checked`).
    """
    Q = int(n_fused)
    solver = solver or refine_poses_checked
    offp = list(accumulate((f.n_persons for f in frames), initial=0))  # first person row of each frame
    vm, vc, vv, vq = _fused_views(frames, q_of, offp)
    l_args, lidar = _fused_lidar(frames, q_of, offp) if params.use_lidar else ((None, None, None), {})
    init, bone_lengths, bone_sigma = _member_priors(q_of, joints, stature, params, Q)
    L = _torso_maps(Q)  # the yaw counts every joint of the fused skeleton
    res = solver(
        vm,
        vc,
        vv,
        vq,
        Q,
        *l_args,
        bone_lengths,
        bone_sigma,
        init,
        max_iter=params.max_iter,
        tol=params.tol,
        unobserved_sigma=params.unobserved_sigma_m,
        cov_map=L,
        **lidar,
    )
    return _fused_poses(res, Q)


def _fused_views(frames: list[NodeFrame], q_of: np.ndarray, offp: list[int]):
    """Every view of the fused persons, all frames at once: view_mean (V, 17, 3), view_cov (V, 17, 3, 3),
    view_valid (V, 17) and the fused person of each (V,); the views of unfused persons are left out.
    offp: the first person row of each frame."""
    vq = q_of[np.concatenate([f.view_person + offp[k] for k, f in enumerate(frames)])]
    vm, vc, vv = (np.concatenate([getattr(f, name) for f in frames]) for name in ("view_mean", "view_cov", "view_valid"))
    keep = vq >= 0
    if not keep.all():
        vm, vc, vv, vq = vm[keep], vc[keep], vv[keep], vq[keep]
    return vm, vc, vv, vq


def _fused_lidar(frames: list[NodeFrame], q_of: np.ndarray, offp: list[int]) -> tuple[tuple, dict]:
    """The LiDAR constraint sets of the fused persons that have any, as the solver's arguments:
    ((lidar_mean (S, 17, 3), lidar_cov (S, 17, 3, 3), lidar_valid (S, 17)), {lidar_person: (S,)}),
    or ((None, None, None), {}) when there are none."""
    l_args, lidar = (None, None, None), {}
    lf = [k for k, f in enumerate(frames) if f.lidar_valid is not None and np.count_nonzero(f.lidar_valid)]
    if lf:
        lq = np.concatenate([q_of[offp[k]:offp[k + 1]] for k in lf])
        lv = np.concatenate([frames[k].lidar_valid for k in lf])
        has = (lq >= 0) & lv.any(axis=1)
        if has.any():
            lm = np.concatenate([frames[k].lidar_mean for k in lf])[has]
            lc = np.concatenate([frames[k].lidar_cov for k in lf])[has]
            l_args, lidar = (lm, lc, lv[has]), dict(lidar_person=lq[has])
    return l_args, lidar


def _member_priors(q_of: np.ndarray, joints: np.ndarray, stature: np.ndarray, params: FusionParams, Q: int):
    """The solver's start and bone priors of the Q fused persons from their members
    (`fusion_kernel.member_means`): init (Q, 17, 3), bone_lengths (Q, B), bone_sigma (Q, B)."""
    ratio = _BONE_RATIO
    init, mean_stature = np.empty((Q, J, 3)), np.empty(Q)
    bone_lengths, bone_sigma = np.empty((Q, ratio.shape[0])), np.empty((Q, ratio.shape[0]))
    if not _kernel.member_means(q_of, joints, stature, ratio, float(params.bone_sigma_frac),
                                float(params.bone_sigma_min_m), init, mean_stature, bone_lengths, bone_sigma):
        raise ValueError("stature must be finite and > 0 m")
    return init, bone_lengths, bone_sigma


def _fused_poses(res, Q: int) -> MultiviewResult:
    """Position, yaw and its variance of the solver's Q skeletons `res` (`MultiviewResult`)."""
    joints = _kernel_layout(res.joints, float)  # no copy for the edge solver's arrays
    valid = _kernel_layout(res.valid, bool)
    cov_f = getattr(res, "covariance", None)  # Cov_F (Q, 2, 2)
    has_cov = cov_f is not None
    cov_f = _kernel_layout(cov_f, float) if has_cov else np.zeros((Q, 2, 2))
    # position = hip midpoint (x_L + x_R) / 2, yaw = atan2(F_y, F_x), var = g^T Cov_F g
    # (`fusion_kernel.skeleton_poses`); a skeleton or Cov_F with NaN / inf is not passed on: the
    # pose of the zeroed skeleton (position 0, yaw 0, var pi^2), zero joints, not ok
    finite, position, yaw, yaw_var = np.empty(Q, bool), np.empty((Q, 2)), np.empty(Q), np.empty(Q)
    _kernel.skeleton_poses(joints, has_cov, cov_f, _YAW_MAP, L_HIP, R_HIP, finite, position, yaw, yaw_var)
    ok = np.asarray(res.converged, bool) & finite
    if not finite.all():
        joints = np.where(finite[:, None, None], joints, 0.0)
    return MultiviewResult(joints, valid, ok, position, yaw, yaw_var)


def _kernel_layout(a, dtype) -> np.ndarray:
    """a as a C-contiguous writeable array of dtype, the kernels' layout (a itself if it is one)."""
    a = np.ascontiguousarray(a, dtype)
    return a if a.flags.writeable else a.copy()


def _person_stack(frames: list[NodeFrame]):
    """The frames' persons in frame order: joints (P, 17, 3), joints_valid (P, 17), stature (P,)
    (zeros / False for a frame that sent no skeletons)."""

    def cat(name, shape, dtype):
        return np.concatenate([np.asarray(getattr(f, name), dtype) if getattr(f, name) is not None
                               else np.zeros((f.n_persons,) + shape, dtype) for f in frames])

    return cat("joints", (J, 3), float), cat("joints_valid", (J,), bool), cat("stature", (), float)


def _frame_rows(frames: list[NodeFrame], n_p: list[int], n_r: list[int], n: int):
    """The n detection rows of the frames (frame by frame: its n_p persons, then its n_r robots):
    offs (K + 1,) each frame's first row, cls (n,), node_of (n,) its frame, prow (n,) its person row
    (-1: a robot), has_views (n,) its frame sent views (`fusion_kernel.frame_rows`)."""
    K = len(frames)
    offs, cls, node_of, prow = (np.empty(K + 1, np.int64), np.empty(n, np.int64), np.empty(n, np.int64),
                                np.empty(n, np.int64))
    has_views = np.empty(n, bool)
    _kernel.frame_rows(np.array(n_p, np.int64), np.array(n_r, np.int64),
                       np.array([f.has_views for f in frames], bool), PERSON, ROBOT, offs, cls, node_of, prow,
                       has_views)
    return offs, cls, node_of, prow, has_views


def _detection_rows(frames: list[NodeFrame], params: FusionParams, n: int):
    """Planar position (n, 2), its covariance (n, 2, 2) with the noise floor, yaw (n,) and its
    variance (n,) with the floor, of the n detection rows (`fusion_kernel.detection_rows`)."""
    pose = np.concatenate([a for f in frames for a in (f.pose, f.robot_pose)], dtype=float)
    pose_cov = np.concatenate([a for f in frames for a in (f.pose_cov, f.robot_pose_cov)], dtype=float)
    pos, cov, yaw, yvar = np.empty((n, 2)), np.empty((n, 2, 2)), np.empty(n), np.empty(n)
    _kernel.detection_rows(pose.reshape(n, 3), pose_cov.reshape(n, 3, 3), params.pos_sigma_floor_m**2,
                           params.yaw_sigma_floor_rad**2, pos, cov, yaw, yvar)
    return pos, cov, yaw, yvar


def fuse_frames(
    frames: list[NodeFrame],
    stamps: list[float],
    params: FusionParams,
    solver: Callable | None = None,
) -> Detections:
    """Fuse frames of different nodes taken at (about) one instant into tracker measurements.

    frames: one per node; stamps: their corrected capture times (CL clock, s).
    The result's stamp is the mean of `stamps`.

    Every detection of every frame is a row n (frame by frame: its persons, then its robots);
    `cluster_rows` gives each row its cluster and each cluster its information-weighted planar
    estimate, `fusion_kernel.cluster_table` the per-cluster yaw sums, best score, size, the
    skeleton of a one-person cluster and the clusters the multi-view MLE fuses,
    `fusion_kernel.merge_multiview` the MLE's results into them, `fusion_kernel.cluster_yaws`
    the yaws' circular means.
    """
    t = float(np.add.reduce(np.asarray(stamps, float)) / len(stamps)) if len(stamps) else 0.0  # = np.mean
    n_p = [f.n_persons for f in frames]
    n_r = [f.robot_pose.shape[0] for f in frames]
    n = sum(n_p) + sum(n_r)
    if n == 0:
        return Detections(t, np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.ones(0), np.zeros(0, bool),
                          np.zeros(0, np.uint8), np.zeros(0), (), np.zeros((0, J, 3)), np.zeros((0, J), bool))
    offs, cls, node_of, prow, has_views = _frame_rows(frames, n_p, n_r, n)
    pos, cov, yaw, yvar = _detection_rows(frames, params, n)
    clusters = cluster_rows(pos, cov, cls, offs, gate_chi2=params.gate_chi2, gate_m=params.gate_m)
    N, cid = clusters.n, clusters.cid
    joints, joints_valid, stature = _person_stack(frames)
    score = np.concatenate([f.score for f in frames], dtype=float)
    ws, wc, wsum, out_sc = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    count, mv_cluster, q_of = np.empty(N, np.int64), np.empty(N, np.int64), np.empty(joints.shape[0], np.int64)
    out_j, out_jv = np.empty((N, J, 3)), np.empty((N, J), bool)
    # per cluster: yaw sums, best score, size; a cluster of one node's person gets that node's
    # skeleton; the multi-view MLE is for people seen by several nodes that all sent views
    Q = _kernel.cluster_table(yaw, yvar, score, prow, cid, has_views, clusters.cls, PERSON, joints, joints_valid,
                              ws, wc, wsum, out_sc, count, out_j, out_jv, mv_cluster, q_of)
    # information-weighted planar fusion per cluster: C = (sum C_k^-1)^-1, p = C sum C_k^-1 p_k
    out_p, out_C = clusters.position, clusters.cov
    if params.multiview and Q:
        mv = multiview_refine(frames, q_of, Q, joints, stature, params, solver)
        # the multi-view MLE skeleton gives position and yaw (one more term of the yaws' circular
        # mean, or the MLE yaw alone: `yaw_with_nodes`); the planar information fusion bounds the
        # covariance from below (the solver's Laplace covariance ignores the nodes' modelling errors)
        _kernel.merge_multiview(mv_cluster[:Q], mv.ok, mv.position, mv.joints, mv.valid, mv.yaw, mv.yaw_var,
                                params.yaw_sigma_floor_rad**2, params.yaw_with_nodes, out_p, out_j, out_jv, ws, wc,
                                wsum)
    # precision-weighted circular mean of the yaws: atan2(sum w sin, sum w cos), var = 1 / sum w
    out_yaw, out_yv, yaw_valid = np.arctan2(ws, wc), np.empty(N), np.empty(N, bool)
    _kernel.cluster_yaws(out_yaw, wsum, params.yaw_sigma_max_rad**2, out_yv, yaw_valid)
    members = MemberTable([f.node_id for f in frames], stamps, node_of, cid, count, pos, cov)
    out_cls = clusters.cls.astype(np.uint8)
    return Detections(t, out_p, out_C, out_yaw, out_yv, yaw_valid, out_cls, out_sc, members, out_j, out_jv)
