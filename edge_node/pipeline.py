"""One frame of one edge node: camera detections + LiDAR scan -> NodeDetections content.

`EdgePipeline.process` runs these steps, each a method below (each timed with the
injected clock, milliseconds in `timings_ms` under the stage name in brackets):

1. collect         [undistort]   person views of every camera: keypoints and box bottoms
                                 undistorted (OpenCV), the box bottom on the floor (the naive
                                 baseline), robot boxes set aside (`_collect`);
2. back-project    [backproject] each view's joints at height priors (eqs. 1-6): first at the
                                 population stature, then at the stature that view's geometry
                                 implies (feet on the floor, head and shoulder heights along
                                 their rays: `stature_from_points` on the column start); views
                                 too far from their camera or with too few joints are dropped
                                 (`_backproject_views`, `_drop_views`);
3. group views     [views]       views of the node's cameras grouped into people (Hungarian on
                                 the views' centres, gate `view_gate_m`); a view that matches
                                 its partner better left/right mirrored is flipped (`_group_views`);
4. start + LiDAR   [lidar]       per-person stature (information-weighted over its views), the
                                 camera-only start (`initial_pose`); LiDAR ROI, clustering,
                                 association to the people, joint constraints (`_lidar`);
5. refine          [mle]         damped-Newton MLE (eq. 7) per person, batched (`_refine`);
6. yaw + assemble  [yaw]         torso yaw and variance, position = hip midpoint and its
                                 covariance; then (stateful, optional) the node's temporal yaw
                                 fusion (`YawFilter`: short tracklets, torso yaw + walking
                                 direction); score, truth id and ground-plane baseline per
                                 person (`_people`);
7. robots          [robots]      robot boxes -> floor position (+ LiDAR yaw) (`_robots`).

numpy in, `EdgeFrame` out; time enters only as the `clock` function and the capture stamps.
The only state is the optional YawFilter (reset() clears it).

Shapes: V person views, P persons, J = 17 joints, N LiDAR points, R robots.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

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
from edge_node.pose.yaw import UNKNOWN_YAW_VAR, torso_yaw
from edge_node.pose.yaw_filter import YawFilter
from edge_node.robots import robot_from_box, yaw_from_points
from schemas.config.perception import PerceptionConfig
from schemas.config.sensors import NodeConfig
from schemas.skeleton import FLIP, L_ANKLE, L_HIP, NUM_JOINTS, R_ANKLE, R_HIP

J = NUM_JOINTS
_FLIP = np.array(FLIP)
_MS_PER_S = 1e3
_NS_PER_S = 1e9
_S_PER_NS = 1e-9
# a view with fewer joints than this back-projected says too little about where its person is
_MIN_VIEW_JOINTS = 3
# mirror test of a view against its partner: both orientations need this many joints in common,
# and the mirrored one must fit by this factor better (the mean joint distance, a clear margin
# over the keypoint noise) to flip the view
_FLIP_MIN_COMMON_JOINTS = 4
_FLIP_RATIO = 0.7
# LiDAR points within sqrt(2) association gates of some person's camera start matter (a person's
# points, or a robot's beside it): the gate on |q - c_p|^2 is this factor times gate^2
_NEAR_GATE_SQ_FACTOR = 2.0
# voxel edge of the LiDAR downsampling (m): a few points per body slice at the clustering's scale
_VOXEL_M = 0.04
# spatial hash of integer voxel coordinates (Teschner et al. 2003, large primes)
_HASH_PRIMES = (73856093, 19349663, 83492791)
# regulariser added to the hip-midpoint covariance (m^2): keeps it positive definite on the wire
_POSITION_COV_FLOOR_M2 = 1e-6
# (length, width) of the bed the robot boxes show (m), `RobotConfig`'s defaults
_ROBOT_SIZE_M = (2.6, 1.0)
# two cameras' robot detections closer than this are one robot (m): under the bed's width plus
# the box back-projection's error, over it two beds cannot stand
_ROBOT_MERGE_M = 1.5
# LiDAR points within this radius of a robot's position (and owned by no person) give its yaw (m):
# a little over half the bed's diagonal
_ROBOT_POINTS_RADIUS_M = 1.6
_UNKNOWN_YAW = 0.0  # yaw of a robot without LiDAR points (rad), with variance UNKNOWN_YAW_VAR
# the EdgeFrame fields that are not in a NodeDetections message
_FRAME_EXTRAS = ("person_truth_id", "ground_plane_xy", "yaw_frame", "yaw_var_frame")


@dataclass
class EdgeFrame:
    """The edge pipeline's result for one frame of one node: the columnar content of a
    NodeDetections message (PLAN.md field names), the stage timings, plus four extras
    that stay on the node (the benches read them): person_truth_id (P,) (simulation),
    ground_plane_xy (P, 2) (the naive baseline: box bottom on the floor), yaw_frame /
    yaw_var_frame (P,) (the torso yaw of this frame alone, before the temporal fusion).

    Not `central_layer.frames.NodeFrame`: that is the central layer's view of a frame
    received from a node (one capture stamp and the arrival time in seconds, poses as
    [x, y, yaw] rows), built from this one (`NodeFrame.from_fields`) or from the message."""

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
        """The NodeDetections fields (without header and the node-side extras), wire dtypes."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__ if k not in _FRAME_EXTRAS}


def _voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point (the first) per voxel-sized cube: points (N, 3) -> (N', 3), in input order."""
    if points.shape[0] < 2:
        return points
    k = np.floor(points / voxel).astype(np.int64)
    h0, h1, h2 = _HASH_PRIMES
    key = (k[:, 0] * h0) ^ (k[:, 1] * h1) ^ (k[:, 2] * h2)
    _, idx = np.unique(key, return_index=True)
    return points[np.sort(idx)]


class _Timer:
    """Milliseconds per named stage, from the injected clock (s)."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.t = clock()
        self.ms: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = self.clock()
        self.ms[name] = self.ms.get(name, 0.0) + (now - self.t) * _MS_PER_S
        self.t = now


@dataclass
class _Views:
    """The person views of one frame, all cameras (V rows)."""

    cam: np.ndarray  # (V,) camera index
    kp: np.ndarray  # (V, 17, 2) distorted
    kp_und: np.ndarray  # (V, 17, 2)
    score_kp: np.ndarray  # (V, 17)
    valid: np.ndarray  # (V, 17)
    bbox: np.ndarray  # (V, 4)
    score: np.ndarray  # (V,)
    truth: np.ndarray  # (V,)
    sigma_px: np.ndarray  # (V,)
    ground: np.ndarray  # (V, 2)

    @staticmethod
    def empty() -> "_Views":
        return _Views(np.zeros(0, int), np.zeros((0, J, 2)), np.zeros((0, J, 2)), np.zeros((0, J)),
                      np.zeros((0, J), bool), np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0),
                      np.zeros((0, 2)))

    @staticmethod
    def concat(parts: list["_Views"]) -> "_Views":
        if not parts:
            return _Views.empty()
        return _Views(*[np.concatenate([getattr(p, f) for p in parts]) for f in _Views.__dataclass_fields__])

    def select(self, keep: np.ndarray) -> "_Views":
        return _Views(*[getattr(self, f)[keep] for f in _Views.__dataclass_fields__])


@dataclass
class _Gaussians:
    """Every view's joints back-projected (V rows): mean (V, 17, 3), cov (V, 17, 3, 3), valid (V, 17),
    the stature they were back-projected at and its sd (V,), the view centres (V, 2)."""

    mean: np.ndarray
    cov: np.ndarray
    valid: np.ndarray
    stature: np.ndarray
    stature_sd: np.ndarray
    center: np.ndarray

    def select(self, keep: np.ndarray) -> "_Gaussians":
        return _Gaussians(*[getattr(self, f)[keep] for f in _Gaussians.__dataclass_fields__])


class _Lidar(NamedTuple):
    """The LiDAR joint constraints (P, 17, 3) / (P, 17, 3, 3) / (P, 17), the points the pipeline
    kept (N, 3) and their owner (N,) (-1: none), or None without a scan."""

    mean: np.ndarray
    cov: np.ndarray
    valid: np.ndarray
    points: np.ndarray | None = None
    point_person: np.ndarray | None = None


class _Poses(NamedTuple):
    """The refined joints (P, 17, 3), their validity (P, 17), the Laplace covariance (P, 51, 51)."""

    joints: np.ndarray
    valid: np.ndarray
    covariance: np.ndarray


class _People(NamedTuple):
    """Per person (P rows): position (P, 2) and cov (P, 2, 2), fused yaw and variance, the frame's
    own torso yaw and variance, mean view score, truth id of its first view, ground-plane baseline (P, 2)."""

    position: np.ndarray
    position_cov: np.ndarray
    yaw: np.ndarray
    yaw_var: np.ndarray
    yaw_frame: np.ndarray
    yaw_var_frame: np.ndarray
    score: np.ndarray
    truth: np.ndarray
    ground: np.ndarray


class _Robots(NamedTuple):
    """Robots (R rows): position (R, 2), cov (R, 2, 2), yaw and variance (R,)."""

    position: np.ndarray
    cov: np.ndarray
    yaw: np.ndarray
    yaw_var: np.ndarray


class EdgePipeline:
    """The per-frame perception of one node (see module docstring)."""

    def __init__(self, node: NodeConfig, perception: PerceptionConfig, rects: np.ndarray | None = None,
                 robot_size: tuple[float, float] = _ROBOT_SIZE_M, temporal_yaw: bool = True) -> None:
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

    # ------------------------------------------------------------------ frame
    def process(
        self, dets: list[Detections2D | None], scan: LidarScan | None = None,
        clock: Callable[[], float] = time.perf_counter, use_lidar: bool | None = None,
    ) -> EdgeFrame:
        """Detections of the node's cameras (list aligned with `node.cameras`, None for a
        camera without a frame) and an optional LiDAR scan -> EdgeFrame (steps 1-7 of the
        module docstring)."""
        if len(dets) != len(self.cameras):
            raise ValueError(f"need one detection set per camera ({len(self.cameras)}), got {len(dets)}")
        use_lidar = self.cfg.use_lidar if use_lidar is None else use_lidar
        tm = _Timer(clock)
        views, robot_boxes, stamps = self._collect(dets)
        tm.lap("undistort")
        views, g = self._drop_views(views, self._backproject_views(views))
        tm.lap("backproject")
        view_person, p = self._group_views(views, g.mean, g.cov, g.valid, g.center)
        tm.lap("views")
        stature = self._person_stature(g, view_person, p)
        start = initial_pose(g.mean, g.cov, g.valid, view_person, p, stature=stature) if p else np.zeros((0, J, 3))
        lidar = self._lidar(scan, use_lidar, start, views, view_person, p)
        tm.lap("lidar")
        poses = self._refine(g, view_person, p, stature, start, lidar if use_lidar else None)
        tm.lap("mle")
        people = self._people(poses, views, view_person, p, stamps)
        tm.lap("yaw")
        robots = self._robots(robot_boxes, lidar.points, lidar.point_person)
        tm.lap("robots")
        return self._frame(stamps, views, view_person, g, lidar, poses, stature, people, robots, tm.ms)

    # ------------------------------------------------------------------ steps
    def _collect(self, dets: list[Detections2D | None]) -> tuple[_Views, list, np.ndarray]:
        """Step 1 -> (person views, [(camera index, robot boxes (R_c, 4))], capture stamps (C,) ns, 0
        for a camera without a frame)."""
        bp = self.cfg.backproject
        kth = self.cfg.detector.keypoint_threshold
        parts, robots = [], []
        stamps = np.zeros(len(self.cameras), dtype=np.int64)
        for ci, (cam, d) in enumerate(zip(self.cameras, dets)):
            if d is None:
                continue
            stamps[ci] = int(round(d.stamp * _NS_PER_S))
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
        return _Views.concat(parts), robots, stamps

    def _backproject(self, v: _Views, stature: np.ndarray, stature_sd: np.ndarray):
        """Eqs. 1-6 for every view's joints at the height priors of statures (V,) ->
        (mean (V, 17, 3), cov (V, 17, 3, 3), valid (V, 17))."""
        zm, zs = joint_height_prior(stature, stature_sd)  # (V, 17)
        n = v.cam.shape[0]
        mean = np.zeros((n, J, 3))
        cov = np.broadcast_to(np.eye(3), (n, J, 3, 3)).copy()
        ok = np.zeros((n, J), bool)
        for ci, cam in enumerate(self.cameras):
            m = v.cam == ci
            if not m.any():
                continue
            mu, c, good = backproject_gaussians(v.kp_und[m], zm[m], v.sigma_px[m, None], zs[m], cam.H)
            mean[m], cov[m], ok[m] = mu, c, good
        return mean, cov, ok & v.valid

    def _backproject_views(self, v: _Views) -> _Gaussians:
        """Step 2, the heights: every view back-projected at the population stature, then
        (`estimate_stature`) again at the stature its column start implies where its feet were seen
        -> _Gaussians (V rows); their centres are set by `_drop_views`."""
        bp = self.cfg.backproject
        nv = v.cam.shape[0]
        s0 = np.full(nv, bp.stature_prior_m)
        mean, cov, valid = self._backproject(v, s0, np.full(nv, bp.stature_sd_m))
        st_sd = np.full(nv, bp.stature_sd_m)
        if bp.estimate_stature and nv:
            q = quadratic_data(mean, cov, valid, np.arange(nv), nv, None, None, None)
            cen = person_centers(q)
            col = column_points(mean, cov, valid, cen)
            feet = valid[:, L_ANKLE] | valid[:, R_ANKLE]
            est, ok = stature_from_points(col, valid, bp.stature_prior_m)
            ok &= feet
            s0 = np.where(ok, est, bp.stature_prior_m)
            st_sd = np.where(ok, bp.stature_est_sd_m, bp.stature_sd_m)
            mean, cov, valid = self._backproject(v, s0, st_sd)
        return _Gaussians(mean, cov, valid, s0, st_sd, np.zeros((nv, 2)))

    def _drop_views(self, v: _Views, g: _Gaussians) -> tuple[_Views, _Gaussians]:
        """Step 2, the cut: sets each view's centre g.center (V, 2) (`person_centers` of the view
        alone), then drops the views with fewer than `_MIN_VIEW_JOINTS` valid joints or a centre
        farther than `max_range_m` from their camera -> (views, Gaussians) of the V' kept."""
        nv = v.cam.shape[0]
        keep = g.valid.sum(axis=1) >= _MIN_VIEW_JOINTS
        if nv:
            g.center = person_centers(quadratic_data(g.mean, g.cov, g.valid, np.arange(nv), nv, None, None, None))
            for ci, cam in enumerate(self.cameras):
                m = v.cam == ci
                keep[m] &= np.linalg.norm(g.center[m] - cam.center[None, :2], axis=1) <= self.cfg.max_range_m
        if keep.all():
            return v, g
        return v.select(keep), g.select(keep)

    def _group_views(self, v: _Views, mean: np.ndarray, cov: np.ndarray, valid: np.ndarray, cen: np.ndarray):
        """Step 3 -> view_person (V,), n_persons; flips mirrored views in place. cen (V, 2) view centres."""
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
        """Mirror view i in place if its joints fit view ref's better left/right swapped."""
        both = valid[i] & valid[ref]
        both_f = valid[i][_FLIP] & valid[ref]
        if both.sum() < _FLIP_MIN_COMMON_JOINTS or both_f.sum() < _FLIP_MIN_COMMON_JOINTS:
            return
        d0 = np.linalg.norm(mean[i, :, :2] - mean[ref, :, :2], axis=-1)[both].mean()
        d1 = np.linalg.norm(mean[i][_FLIP, :2] - mean[ref, :, :2], axis=-1)[both_f].mean()
        if d1 < _FLIP_RATIO * d0:
            for arr in (mean, cov, valid, v.kp, v.kp_und, v.score_kp, v.valid):
                arr[i] = arr[i][_FLIP]

    def _person_stature(self, g: _Gaussians, view_person: np.ndarray, p: int) -> np.ndarray:
        """Step 4: each person's stature (P,), the information-weighted mean of its views' statures."""
        w = 1.0 / g.stature_sd**2
        if not p:
            return np.full(p, self.cfg.backproject.stature_prior_m)
        return np.bincount(view_person, weights=w * g.stature, minlength=p) / np.bincount(view_person, weights=w,
                                                                                          minlength=p)

    def _lidar(self, scan: LidarScan | None, use_lidar: bool, start: np.ndarray, v: _Views,
               view_person: np.ndarray, p: int) -> _Lidar:
        """Step 4, LiDAR: the points near the people's starts (P, 17, 3) clustered, associated to
        the people and turned into joint constraints; no constraint without a scan or people."""
        none = _Lidar(np.zeros((p, J, 3)), np.broadcast_to(np.eye(3), (p, J, 3, 3)).copy(), np.zeros((p, J), bool))
        if not (use_lidar and scan is not None and scan.points.shape[0] and p):
            return none
        lc = self.cfg.lidar
        pxy = 0.5 * (start[:, L_HIP, :2] + start[:, R_HIP, :2])
        points = self._lidar_points(scan, pxy)
        cl = cluster_points(points, scan.origin, scan.angular_step_rad, base_m=lc.cluster_base_m,
                            spacing_factor=lc.cluster_spacing_factor, min_points=lc.min_points)
        point_person = associate_points(points, cl, self.cameras, view_person, v.cam, v.bbox, pxy, lc)
        mean, cov, valid = lidar_constraints(points, point_person, p, scan.origin, start, lc)
        return _Lidar(mean, cov, valid, points, point_person)

    def _lidar_points(self, scan: LidarScan, pxy: np.ndarray) -> np.ndarray:
        """The scan's points (N, 3) in the ROI and near some person (pxy (P, 2) hip midpoints of the
        starts), voxel-downsampled -> (N', 3)."""
        lc = self.cfg.lidar
        m = roi_mask(scan.points, self.rects, scan.origin, z_min=lc.z_min_m, z_max=lc.z_max_m,
                     margin=lc.wall_margin_m)
        pts = scan.points[m]
        # only points that can belong to a detected person (or a robot beside it) matter
        # min_p |q - c_p|^2 <= 2 gate^2, as (N, P) planes (no reduction over a length-2 axis)
        d2 = (pts[:, 0, None] - pxy[None, :, 0]) ** 2 + (pts[:, 1, None] - pxy[None, :, 1]) ** 2
        near = d2.min(axis=1) <= lc.assoc_gate_m**2 * _NEAR_GATE_SQ_FACTOR
        return _voxel_downsample(pts[near], _VOXEL_M)

    def _refine(self, g: _Gaussians, view_person: np.ndarray, p: int, stature: np.ndarray, start: np.ndarray,
                lidar: _Lidar | None) -> _Poses:
        """Step 5: eq. 7 from the camera start (the LiDAR terms, if given, are convex and pull it in
        depth), bone lengths from the statures (P,)."""
        if not p:
            return _Poses(np.zeros((0, J, 3)), np.zeros((0, J), bool), np.zeros((0, 3 * J, 3 * J)))
        mc = self.cfg.mle
        lm, lcv, lv = (lidar.mean, lidar.cov, lidar.valid) if lidar is not None else (None, None, None)
        bl = bone_lengths_from_stature(stature)
        res = refine_poses(g.mean, g.cov, g.valid, view_person, p, lm, lcv, lv, bl,
                           bone_sigma(bl, mc.bone_sigma_frac, mc.bone_sigma_min_m), start,
                           max_iter=mc.max_iter, tol=mc.tol, unobserved_sigma=mc.unobserved_sigma_m)
        return _Poses(res.joints, res.valid, res.covariance)

    def _people(self, poses: _Poses, v: _Views, view_person: np.ndarray, p: int, stamps: np.ndarray) -> _People:
        """Step 6: yaw, position and its covariance, score, truth id and ground-plane baseline."""
        joints, covar = poses.joints, poses.covariance
        yaw, yaw_var = torso_yaw(joints, np.ones_like(poses.valid), covar) if p else (np.zeros(0), np.zeros(0))
        position = 0.5 * (joints[:, L_HIP, :2] + joints[:, R_HIP, :2])
        yaw_frame, yaw_var_frame = yaw.copy(), yaw_var.copy()
        if self.yaw_filter is not None and stamps.any():
            yaw, yaw_var = self.yaw_filter.update(float(stamps.max()) * _S_PER_NS, position, yaw, yaw_var)
        score, truth, ground = _view_summaries(v, view_person, p)
        return _People(position, _hip_midpoint_cov(covar, p), yaw, yaw_var, yaw_frame, yaw_var_frame,
                       score, truth, ground)

    def _robots(self, robots: list, lidar_points: np.ndarray | None, point_person: np.ndarray | None) -> _Robots:
        """Step 7: every camera's robot boxes -> floor positions, detections of one robot by two cameras
        merged (information weighted), yaw from the LiDAR points near it that no person owns."""
        pos, cov = [], []
        for ci, boxes in robots:
            p_, c_ = robot_from_box(boxes, self.cameras[ci], self.robot_size)
            pos.extend(p_)
            cov.extend(c_)
        if not pos:
            return _Robots(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.zeros(0))
        out_p, out_c = _merge_robots(np.array(pos), np.array(cov))
        yaws, yvars = [], []
        for rp in out_p:
            if lidar_points is not None and lidar_points.shape[0]:
                near = (np.linalg.norm(lidar_points[:, :2] - rp, axis=1) < _ROBOT_POINTS_RADIUS_M) & (point_person < 0)
                y, yv = yaw_from_points(lidar_points[near])
            else:
                y, yv = _UNKNOWN_YAW, UNKNOWN_YAW_VAR
            yaws.append(y)
            yvars.append(yv)
        return _Robots(np.array(out_p), np.array(out_c), np.array(yaws), np.array(yvars))

    def _frame(self, stamps: np.ndarray, v: _Views, view_person: np.ndarray, g: _Gaussians, lidar: _Lidar,
               poses: _Poses, stature: np.ndarray, people: _People, robots: _Robots,
               timings_ms: dict[str, float]) -> EdgeFrame:
        """The frame's columns in wire dtypes: keypoints and their scores zeroed where not valid."""
        return EdgeFrame(
            node_id=self.node.id, cameras=list(self.camera_ids), camera_capture_ns=stamps,
            view_person=view_person.astype(np.int32), view_camera=v.cam.astype(np.int32),
            view_keypoints_px=v.kp_und.astype(np.float32) * g.valid[..., None],
            view_keypoint_score=np.where(g.valid, v.score_kp, 0.0).astype(np.float32),
            view_bbox_px=v.bbox.astype(np.float32), view_mean=g.mean, view_cov=g.cov, view_valid=g.valid,
            lidar_mean=lidar.mean, lidar_cov=lidar.cov, lidar_valid=lidar.valid,
            joints=poses.joints, joints_valid=poses.valid, stature_m=stature, position=people.position,
            position_cov=people.position_cov, yaw=people.yaw, yaw_var=people.yaw_var, score=people.score,
            robot_position=robots.position, robot_position_cov=robots.cov, robot_yaw=robots.yaw,
            robot_yaw_var=robots.yaw_var, timings_ms=timings_ms, health={},
            person_truth_id=people.truth, ground_plane_xy=people.ground, yaw_frame=people.yaw_frame,
            yaw_var_frame=people.yaw_var_frame,
        )


def _hip_midpoint_cov(covar: np.ndarray, p: int) -> np.ndarray:
    """Covariance (P, 2, 2) of the hip midpoint (x_L + x_R) / 2 from the joints' (P, 51, 51):
    (C_LL + C_RR + C_LR + C_RL) / 4, symmetrised, plus a floor."""
    C = covar.reshape(p, J, 3, J, 3)
    pc = 0.25 * (C[:, L_HIP, :2, L_HIP, :2] + C[:, R_HIP, :2, R_HIP, :2]
                 + C[:, L_HIP, :2, R_HIP, :2] + C[:, R_HIP, :2, L_HIP, :2])
    return 0.5 * (pc + np.swapaxes(pc, -1, -2)) + _POSITION_COV_FLOOR_M2 * np.eye(2)


def _view_summaries(v: _Views, view_person: np.ndarray, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per person from its views: mean detection score (P,), the truth id of its first view (P,)
    (-1 without), mean ground-plane baseline (P, 2)."""
    if not p:
        return np.zeros(0), np.full(p, -1, np.int64), np.zeros((p, 2))
    score = np.bincount(view_person, weights=v.score, minlength=p) / np.maximum(np.bincount(view_person, minlength=p), 1)
    first = np.full(p, -1)
    for i in range(view_person.shape[0] - 1, -1, -1):
        first[view_person[i]] = i
    truth = v.truth[first]
    ground = np.stack([np.bincount(view_person, weights=v.ground[:, k], minlength=p) for k in range(2)], -1)
    ground /= np.bincount(view_person, minlength=p)[:, None]
    return score, truth, ground


def _merge_robots(pos: np.ndarray, cov: np.ndarray) -> tuple[list, list]:
    """Robot detections pos (R, 2), cov (R, 2, 2) -> one (position (2,), cov (2, 2)) per group of
    detections within `_ROBOT_MERGE_M` of a first one, information weighted."""
    out_p, out_c = [], []
    used = np.zeros(len(pos), bool)
    for i in range(len(pos)):
        if used[i]:
            continue
        grp = np.flatnonzero(~used & (np.linalg.norm(pos - pos[i], axis=1) < _ROBOT_MERGE_M))
        used[grp] = True
        info = np.linalg.inv(cov[grp]).sum(0)
        c = np.linalg.inv(info)
        out_p.append(c @ np.einsum("gij,gj->i", np.linalg.inv(cov[grp]), pos[grp]))
        out_c.append(c)
    return out_p, out_c
