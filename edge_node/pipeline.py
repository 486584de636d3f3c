"""One frame of one edge node: camera detections + LiDAR scan -> NodeDetections content.

Stages (each timed with the injected clock, milliseconds in `timings_ms`):

1. undistort   keypoints and box bottoms of person detections (OpenCV);
2. backproject each view's joints at height priors (eqs. 1-6): first at the
               population stature, then at the stature that view's geometry
               implies (feet on the floor, head and shoulder heights along
               their rays: `stature_from_points` on the column start);
3. views       group views of the node's cameras into people (Hungarian on
               the views' centres, gate `view_gate_m`); a view that matches
               its partner better left/right mirrored is flipped;
4. lidar       ROI, clustering, association to the people, joint constraints;
5. mle         column start + damped-Newton MLE (eq. 7) per person, batched;
6. yaw         torso yaw and variance, position = hip midpoint and its covariance;
               then (stateful, optional) the node's temporal yaw fusion
               (`YawFilter`: short tracklets, torso yaw + walking direction);
7. robots      robot boxes -> floor position (+ LiDAR yaw).

numpy in, `NodeFrame` out; time enters only as the `clock` function and the
capture stamps. The only state is the optional YawFilter (reset() clears it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from edge_node.backproject import backproject_gaussians
from edge_node.camera import CameraGeometry
from edge_node.detectors.base import PERSON, ROBOT, Detections2D
from edge_node.lidar.associate import associate_points, lidar_constraints
from edge_node.lidar.cluster import cluster_points
from edge_node.lidar.roi import roi_mask
from edge_node.lidar.scan import LidarScan
from edge_node.pose.anthropometry import bone_lengths_from_stature, bone_sigma, joint_height_prior
from edge_node.pose.mle import (
    column_points,
    initial_pose,
    person_centers,
    quadratic_data,
    refine_poses,
    stature_from_points,
)
from edge_node.pose.yaw import torso_yaw
from edge_node.pose.yaw_filter import YawFilter
from edge_node.robots import robot_from_box, yaw_from_points
from schemas.config.perception import PerceptionConfig
from schemas.config.sensors import NodeConfig
from schemas.skeleton import FLIP, L_HIP, R_HIP

_FLIP = np.array(FLIP)


@dataclass
class NodeFrame:
    """The columnar content of a NodeDetections message (PLAN.md field names), plus
    two bench-only extras: person_truth_id (P,) (simulation) and ground_plane_xy (P, 2)
    (the naive baseline: box bottom on the floor)."""

    node_id: str
    cameras: list[str]
    camera_capture_ns: np.ndarray
    view_person: np.ndarray
    view_camera: np.ndarray
    view_keypoints_px: np.ndarray
    view_keypoint_score: np.ndarray
    view_bbox_px: np.ndarray
    view_mean: np.ndarray
    view_cov: np.ndarray
    view_valid: np.ndarray
    lidar_mean: np.ndarray
    lidar_cov: np.ndarray
    lidar_valid: np.ndarray
    joints: np.ndarray
    joints_valid: np.ndarray
    stature_m: np.ndarray
    position: np.ndarray
    position_cov: np.ndarray
    yaw: np.ndarray
    yaw_var: np.ndarray
    score: np.ndarray
    robot_position: np.ndarray
    robot_position_cov: np.ndarray
    robot_yaw: np.ndarray
    robot_yaw_var: np.ndarray
    timings_ms: dict[str, float] = field(default_factory=dict)
    health: dict[str, str] = field(default_factory=dict)
    person_truth_id: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    ground_plane_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    yaw_frame: np.ndarray = field(default_factory=lambda: np.zeros(0))  # torso yaw of this frame alone
    yaw_var_frame: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_persons(self) -> int:
        return int(self.position.shape[0])

    def wire_fields(self) -> dict:
        """The NodeDetections fields (without header and bench extras), wire dtypes."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k not in ("person_truth_id", "ground_plane_xy", "yaw_frame", "yaw_var_frame")}
        return d


def _voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the first) per voxel-sized cube."""
    if points.shape[0] < 2:
        return points
    k = np.floor(points / voxel).astype(np.int64)
    key = (k[:, 0] * 73856093) ^ (k[:, 1] * 19349663) ^ (k[:, 2] * 83492791)  # spatial hash (Teschner et al.)
    _, idx = np.unique(key, return_index=True)
    return points[np.sort(idx)]


class _Timer:
    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.t = clock()
        self.ms: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = self.clock()
        self.ms[name] = self.ms.get(name, 0.0) + (now - self.t) * 1e3
        self.t = now


@dataclass
class _Views:
    cam: np.ndarray  # (V,)
    kp: np.ndarray  # (V, 17, 2) distorted
    kp_und: np.ndarray  # (V, 17, 2)
    score_kp: np.ndarray  # (V, 17)
    valid: np.ndarray  # (V, 17)
    bbox: np.ndarray  # (V, 4)
    score: np.ndarray  # (V,)
    truth: np.ndarray  # (V,)
    sigma_px: np.ndarray  # (V,)
    ground: np.ndarray  # (V, 2)


class EdgePipeline:
    """The per-frame perception of one node (see module docstring)."""

    def __init__(self, node: NodeConfig, perception: PerceptionConfig, rects: np.ndarray | None = None,
                 robot_size: tuple[float, float] = (2.6, 1.0), temporal_yaw: bool = True) -> None:
        self.node = node
        self.cfg = perception
        self.cameras = [CameraGeometry(c) for c in node.cameras]
        self.camera_ids = [c.id for c in node.cameras]
        self.rects = np.zeros((0, 4)) if rects is None else np.asarray(rects, dtype=float).reshape(-1, 4)
        self.robot_size = robot_size
        self.yaw_filter = YawFilter() if temporal_yaw else None

    def reset(self) -> None:
        """Forget the temporal yaw state (e.g. after a long stall)."""
        if self.yaw_filter is not None:
            self.yaw_filter = YawFilter()

    # ------------------------------------------------------------------ stages
    def _collect(self, dets: list[Detections2D | None]) -> tuple[_Views, list, np.ndarray]:
        bp = self.cfg.backproject
        kth = self.cfg.detector.keypoint_threshold
        parts, robots = [], []
        stamps = np.zeros(len(self.cameras), dtype=np.int64)
        for ci, (cam, d) in enumerate(zip(self.cameras, dets)):
            if d is None:
                continue
            stamps[ci] = int(round(d.stamp * 1e9))
            rob = d.class_id == ROBOT
            if rob.any():
                robots.append((ci, d.bbox_px[rob]))
            per = d.select(d.class_id == PERSON)
            if per.n == 0:
                continue
            valid = per.keypoint_valid & (per.keypoint_score >= kth)
            und = cam.undistort(np.where(valid[..., None], per.keypoints_px, cam.cfg.cx))
            bottom = np.column_stack([(per.bbox_px[:, 0] + per.bbox_px[:, 2]) / 2, per.bbox_px[:, 3]])
            bottom_u = cam.undistort(bottom)
            gp, _, _ = backproject_gaussians(bottom_u, np.zeros(per.n), np.ones(per.n), np.zeros(per.n), cam.H)
            h = per.bbox_px[:, 3] - per.bbox_px[:, 1]
            parts.append(_Views(
                cam=np.full(per.n, ci), kp=per.keypoints_px, kp_und=und, score_kp=per.keypoint_score, valid=valid,
                bbox=per.bbox_px, score=per.score, truth=per.truth_id,
                sigma_px=bp.px_sigma_base + bp.px_sigma_box_frac * h, ground=gp[:, :2],
            ))
        if parts:
            views = _Views(*[np.concatenate([getattr(p, f) for p in parts]) for f in _Views.__dataclass_fields__])
        else:
            views = _Views(np.zeros(0, int), np.zeros((0, 17, 2)), np.zeros((0, 17, 2)), np.zeros((0, 17)),
                           np.zeros((0, 17), bool), np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0),
                           np.zeros((0, 2)))
        return views, robots, stamps

    def _backproject(self, v: _Views, stature: np.ndarray, stature_sd: np.ndarray):
        zm, zs = joint_height_prior(stature, stature_sd)  # (V, 17)
        n = v.cam.shape[0]
        mean = np.zeros((n, 17, 3))
        cov = np.broadcast_to(np.eye(3), (n, 17, 3, 3)).copy()
        ok = np.zeros((n, 17), bool)
        for ci, cam in enumerate(self.cameras):
            m = v.cam == ci
            if not m.any():
                continue
            mu, c, good = backproject_gaussians(v.kp_und[m], zm[m], v.sigma_px[m, None], zs[m], cam.H)
            mean[m], cov[m], ok[m] = mu, c, good
        return mean, cov, ok & v.valid

    def _group_views(self, v: _Views, mean: np.ndarray, cov: np.ndarray, valid: np.ndarray, cen: np.ndarray):
        """-> view_person (V,), n_persons; flips mirrored views in place. cen (V, 2) view centres."""
        n = v.cam.shape[0]
        if n == 0:
            return np.zeros(0, np.int64), 0
        person = np.full(n, -1, dtype=np.int64)
        p_cen: list[np.ndarray] = []
        p_ref: list[int] = []
        for ci in range(len(self.cameras)):
            idx = np.flatnonzero(v.cam == ci)
            if idx.size == 0:
                continue
            if p_cen:
                D = np.linalg.norm(cen[idx, None, :] - np.asarray(p_cen)[None], axis=-1)
                rows, cols = linear_sum_assignment(D)
                for r, c in zip(rows, cols):
                    if D[r, c] <= self.cfg.view_gate_m:
                        person[idx[r]] = c
                        self._maybe_flip(idx[r], p_ref[c], v, mean, cov, valid)
            for i in idx:
                if person[i] < 0:
                    person[i] = len(p_cen)
                    p_cen.append(cen[i])
                    p_ref.append(i)
        return person, len(p_cen)

    @staticmethod
    def _maybe_flip(i: int, ref: int, v: _Views, mean, cov, valid) -> None:
        both = valid[i] & valid[ref]
        both_f = valid[i][_FLIP] & valid[ref]
        if both.sum() < 4 or both_f.sum() < 4:
            return
        d0 = np.linalg.norm(mean[i, :, :2] - mean[ref, :, :2], axis=-1)[both].mean()
        d1 = np.linalg.norm(mean[i][_FLIP, :2] - mean[ref, :, :2], axis=-1)[both_f].mean()
        if d1 < 0.7 * d0:
            for arr in (mean, cov, valid, v.kp, v.kp_und, v.score_kp, v.valid):
                arr[i] = arr[i][_FLIP]

    # ------------------------------------------------------------------ frame
    def process(
        self, dets: list[Detections2D | None], scan: LidarScan | None = None,
        clock: Callable[[], float] = time.perf_counter, use_lidar: bool | None = None,
    ) -> NodeFrame:
        """Detections of the node's cameras (list aligned with `node.cameras`, None for a
        camera without a frame) and an optional LiDAR scan -> NodeFrame."""
        if len(dets) != len(self.cameras):
            raise ValueError(f"need one detection set per camera ({len(self.cameras)}), got {len(dets)}")
        cfg = self.cfg
        bp = cfg.backproject
        use_lidar = cfg.use_lidar if use_lidar is None else use_lidar
        tm = _Timer(clock)
        v, robots, stamps = self._collect(dets)
        tm.lap("undistort")

        nv = v.cam.shape[0]
        s0 = np.full(nv, bp.stature_prior_m)
        mean, cov, valid = self._backproject(v, s0, np.full(nv, bp.stature_sd_m))
        st_sd = np.full(nv, bp.stature_sd_m)
        if bp.estimate_stature and nv:
            q = quadratic_data(mean, cov, valid, np.arange(nv), nv, None, None, None)
            cen = person_centers(q)
            col = column_points(mean, cov, valid, cen)
            feet = valid[:, 15] | valid[:, 16]
            est, ok = stature_from_points(col, valid, bp.stature_prior_m)
            ok &= feet
            s0 = np.where(ok, est, bp.stature_prior_m)
            st_sd = np.where(ok, bp.stature_est_sd_m, bp.stature_sd_m)
            mean, cov, valid = self._backproject(v, s0, st_sd)
        # drop views too far from their camera or with too few joints
        keep = valid.sum(axis=1) >= 3
        cen = np.zeros((nv, 2))
        if nv:
            cen = person_centers(quadratic_data(mean, cov, valid, np.arange(nv), nv, None, None, None))
            for ci, cam in enumerate(self.cameras):
                m = v.cam == ci
                keep[m] &= np.linalg.norm(cen[m] - cam.center[None, :2], axis=1) <= cfg.max_range_m
        if not keep.all():
            v = _Views(*[getattr(v, f)[keep] for f in _Views.__dataclass_fields__])
            mean, cov, valid, s0, st_sd, cen = mean[keep], cov[keep], valid[keep], s0[keep], st_sd[keep], cen[keep]
            nv = int(keep.sum())
        tm.lap("backproject")

        view_person, p = self._group_views(v, mean, cov, valid, cen)
        tm.lap("views")

        # per-person stature: the information-weighted mean of its views' estimates
        w = 1.0 / st_sd**2
        stature = np.full(p, bp.stature_prior_m)
        if p:
            stature = np.bincount(view_person, weights=w * s0, minlength=p) / np.bincount(view_person, weights=w, minlength=p)
        init_cam = initial_pose(mean, cov, valid, view_person, p, stature=stature) if p else np.zeros((0, 17, 3))
        lidar_mean = np.zeros((p, 17, 3))
        lidar_cov = np.broadcast_to(np.eye(3), (p, 17, 3, 3)).copy()
        lidar_valid = np.zeros((p, 17), bool)
        lidar_points = None
        point_person = None
        if use_lidar and scan is not None and scan.points.shape[0] and p:
            lc = cfg.lidar
            m = roi_mask(scan.points, self.rects, scan.origin, z_min=lc.z_min_m, z_max=lc.z_max_m,
                         margin=lc.wall_margin_m)
            pxy = 0.5 * (init_cam[:, L_HIP, :2] + init_cam[:, R_HIP, :2])
            pts = scan.points[m]
            # only points that can belong to a detected person (or a robot beside it) matter
            # min_p |q - c_p|^2 <= 2 gate^2, as (N, P) planes (no reduction over a length-2 axis)
            d2 = (pts[:, 0, None] - pxy[None, :, 0]) ** 2 + (pts[:, 1, None] - pxy[None, :, 1]) ** 2
            near = d2.min(axis=1) <= lc.assoc_gate_m**2 * 2.0
            lidar_points = _voxel_downsample(pts[near], 0.04)
            cl = cluster_points(lidar_points, scan.origin, scan.angular_step_rad, base_m=lc.cluster_base_m,
                                spacing_factor=lc.cluster_spacing_factor, min_points=lc.min_points)
            point_person = associate_points(lidar_points, cl, self.cameras, view_person, v.cam, v.bbox, pxy, lc)
            lidar_mean, lidar_cov, lidar_valid = lidar_constraints(
                lidar_points, point_person, p, scan.origin, init_cam, lc)
        tm.lap("lidar")

        mc = cfg.mle
        if p:
            lm, lcv, lv = (lidar_mean, lidar_cov, lidar_valid) if use_lidar else (None, None, None)
            # the camera start stays the start: the LiDAR terms are convex and pull it in depth
            init = init_cam
            bl = bone_lengths_from_stature(stature)
            res = refine_poses(mean, cov, valid, view_person, p, lm, lcv, lv, bl,
                               bone_sigma(bl, mc.bone_sigma_frac, mc.bone_sigma_min_m), init,
                               max_iter=mc.max_iter, tol=mc.tol, unobserved_sigma=mc.unobserved_sigma_m)
            joints, jvalid, covar = res.joints, res.valid, res.covariance
        else:
            joints, jvalid, covar = np.zeros((0, 17, 3)), np.zeros((0, 17), bool), np.zeros((0, 51, 51))
        tm.lap("mle")

        yaw, yaw_var = torso_yaw(joints, np.ones_like(jvalid), covar) if p else (np.zeros(0), np.zeros(0))
        position = 0.5 * (joints[:, L_HIP, :2] + joints[:, R_HIP, :2])
        yaw_frame, yaw_var_frame = yaw.copy(), yaw_var.copy()
        if self.yaw_filter is not None and stamps.any():
            yaw, yaw_var = self.yaw_filter.update(float(stamps.max()) * 1e-9, position, yaw, yaw_var)
        C = covar.reshape(p, 17, 3, 17, 3)
        pc = 0.25 * (C[:, L_HIP, :2, L_HIP, :2] + C[:, R_HIP, :2, R_HIP, :2]
                     + C[:, L_HIP, :2, R_HIP, :2] + C[:, R_HIP, :2, L_HIP, :2])
        pc = 0.5 * (pc + np.swapaxes(pc, -1, -2)) + 1e-6 * np.eye(2)
        score = np.bincount(view_person, weights=v.score, minlength=p) / np.maximum(np.bincount(view_person, minlength=p), 1) if p else np.zeros(0)
        truth = np.full(p, -1, np.int64)
        ground = np.zeros((p, 2))
        if p:
            first = np.full(p, -1)
            for i in range(nv - 1, -1, -1):
                first[view_person[i]] = i
            truth = v.truth[first]
            ground = np.stack([np.bincount(view_person, weights=v.ground[:, k], minlength=p) for k in range(2)], -1)
            ground /= np.bincount(view_person, minlength=p)[:, None]
        tm.lap("yaw")

        rpos, rcov, ryaw, ryv = self._robots(robots, lidar_points, point_person)
        tm.lap("robots")

        return NodeFrame(
            node_id=self.node.id, cameras=list(self.camera_ids), camera_capture_ns=stamps,
            view_person=view_person.astype(np.int32), view_camera=v.cam.astype(np.int32),
            view_keypoints_px=v.kp_und.astype(np.float32) * valid[..., None],
            view_keypoint_score=np.where(valid, v.score_kp, 0.0).astype(np.float32),
            view_bbox_px=v.bbox.astype(np.float32), view_mean=mean, view_cov=cov, view_valid=valid,
            lidar_mean=lidar_mean, lidar_cov=lidar_cov, lidar_valid=lidar_valid,
            joints=joints, joints_valid=jvalid, stature_m=stature, position=position, position_cov=pc,
            yaw=yaw, yaw_var=yaw_var, score=score, robot_position=rpos, robot_position_cov=rcov,
            robot_yaw=ryaw, robot_yaw_var=ryv, timings_ms=tm.ms, health={},
            person_truth_id=truth, ground_plane_xy=ground, yaw_frame=yaw_frame, yaw_var_frame=yaw_var_frame,
        )

    def _robots(self, robots, lidar_points, point_person):
        pos, cov = [], []
        for ci, boxes in robots:
            p_, c_ = robot_from_box(boxes, self.cameras[ci], self.robot_size)
            pos.extend(p_)
            cov.extend(c_)
        if not pos:
            return np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.zeros(0)
        pos, cov = np.array(pos), np.array(cov)
        # merge detections of the same robot seen by two cameras (information weighted)
        out_p, out_c = [], []
        used = np.zeros(len(pos), bool)
        for i in range(len(pos)):
            if used[i]:
                continue
            grp = np.flatnonzero(~used & (np.linalg.norm(pos - pos[i], axis=1) < 1.5))
            used[grp] = True
            info = np.linalg.inv(cov[grp]).sum(0)
            c = np.linalg.inv(info)
            out_p.append(c @ np.einsum("gij,gj->i", np.linalg.inv(cov[grp]), pos[grp]))
            out_c.append(c)
        yaws, yvars = [], []
        for rp in out_p:
            if lidar_points is not None and lidar_points.shape[0]:
                near = (np.linalg.norm(lidar_points[:, :2] - rp, axis=1) < 1.6) & (point_person < 0)
                y, yv = yaw_from_points(lidar_points[near])
            else:
                y, yv = 0.0, float(np.pi**2)
            yaws.append(y)
            yvars.append(yv)
        return np.array(out_p), np.array(out_c), np.array(yaws), np.array(yvars)
