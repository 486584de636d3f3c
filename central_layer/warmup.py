"""Warm the central layer's compiled kernels on synthetic inputs of its own.

numba compiles a kernel the first time it is called with new argument types
(or loads it from its on-disk cache); a kernel compiled in the middle of a
live run stalls the process for seconds. `warm_central` calls every kernel the
live loop calls, with the argument types of a live run, before the process
declares itself alive:

1. fusion + tracking (`fusion_kernel`, `tracking_kernel` and the edge node's
   multi-view MLE, `edge_node.pose.mle_kernel`): `WARM_STEPS` tracker steps of
   `synthetic_frames`, N_NODES nodes x N_PEOPLE people walking past each other,
   then the tracks extrapolated to the publish time;
2. planning (`qp_kernel`, `safety_kernel`): `WARM_PLANS` planner steps with
   N_PEOPLE people walking towards the bed along the route.

The frames are shaped like the edge node's: per view and joint a Gaussian
elongated along the camera ray (VIEW_ALONG_SIGMA_M along, VIEW_ACROSS_SIGMA_M
across), the node's refined skeleton JOINT_SIGMA_M off the truth. Nothing here
reads the simulator or the benchmarks; `bench.timing_fusion` times these same
frames.
"""

from __future__ import annotations

import numpy as np

from central_layer.frames import NodeFrame
from central_layer.planning.planner import Planner
from central_layer.tracker import Tracker, fusion_params
from edge_node.pose.anthropometry import template_pose
from schemas.config.planning import BaselinesConfig, MPCConfig, PSFieldConfig, RobotConfig
from schemas.config.safety import SafetyConfig
from schemas.config.tracking import TrackerConfig
from schemas.config.world import HallwayConfig

N_NODES, N_PEOPLE = 4, 10
STATURE_M = 1.72  # everyone's stature (m)
NODE_SPACING_M = 3.5  # node k hangs at x = 2.0 + k * spacing on the corridor's centre line (m)
CAMERA_HALF_BAR_M, CAMERA_HEIGHT_M = 1.5, 3.0  # each node's two cameras: +-1.5 m along x, 3 m up
VIEW_ALONG_SIGMA_M, VIEW_ACROSS_SIGMA_M = 0.5, 0.03  # back-projection Gaussian along / across the ray (m)
VIEW_RAY_NOISE_M = 0.15  # 1-sigma offset of a view's joints along its ray (m)
JOINT_SIGMA_M = 0.02  # the node's refined skeleton off the truth (m)
POSE_SIGMA = (0.05, 0.05, 0.15)  # node pose 1-sigma [x m, y m, yaw rad]
WALK_SPEED_MPS = 1.2
FRAME_DT_S = 0.1  # the nodes' frame period (s)
STEP_LAG_S = 0.01  # the tracker steps this long after the frames' capture (s)
WARM_STEPS = 7  # tracker steps: enough for tracks to be confirmed and every update path to run
WARM_PLANS = 3  # planner steps
ROUTE = ((1.5, 0.0), (14.25, 0.0), (14.25, 8.5))  # the default hallway's route: corridor A, then B (m)


def _views(joints: np.ndarray, cam: np.ndarray, rng: np.random.Generator):
    """Back-projection-like Gaussians of joints (P, 17, 3) seen from camera position cam (3,)."""
    ray = joints - cam
    e = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
    along, across = VIEW_ALONG_SIGMA_M, VIEW_ACROSS_SIGMA_M
    cov = across**2 * np.eye(3) + (along**2 - across**2) * e[..., :, None] * e[..., None, :]
    noise = rng.normal(size=joints.shape) * across + rng.normal(size=joints.shape[:-1] + (1,)) * VIEW_RAY_NOISE_M * e
    return joints + noise, cov


def synthetic_frames(t: float, positions: np.ndarray, yaw: np.ndarray, rng: np.random.Generator) -> list[NodeFrame]:
    """One frame per node at time t for people at positions (P, 2), yaw (P,); every node's two
    cameras see everyone (2 P views per node)."""
    P = positions.shape[0]
    stature = np.full(P, STATURE_M)
    truth = template_pose(stature, positions, yaw)
    frames = []
    for k in range(N_NODES):
        centre = np.array([2.0 + NODE_SPACING_M * k, 0.0])
        cams = [np.array([centre[0] - CAMERA_HALF_BAR_M, centre[1], CAMERA_HEIGHT_M]),
                np.array([centre[0] + CAMERA_HALF_BAR_M, centre[1], CAMERA_HEIGHT_M])]
        vm, vc, vp = [], [], []
        for cam in cams:
            m, c = _views(truth, cam, rng)
            vm.append(m)
            vc.append(c)
            vp.append(np.arange(P))
        joints = truth + rng.normal(0, JOINT_SIGMA_M, truth.shape)
        pos = 0.5 * (joints[:, 11, :2] + joints[:, 12, :2])
        pose = np.concatenate([pos, yaw[:, None]], 1)
        pose_cov = np.broadcast_to(np.diag(np.square(POSE_SIGMA)), (P, 3, 3)).copy()
        frames.append(NodeFrame(
            node_id=f"isn{k + 1}", stamp=t, arrival=t, pose=pose, pose_cov=pose_cov, score=np.ones(P),
            view_person=np.concatenate(vp), view_mean=np.concatenate(vm), view_cov=np.concatenate(vc),
            view_valid=np.ones((2 * P, 17), bool), lidar_mean=np.zeros((P, 17, 3)),
            lidar_cov=np.broadcast_to(np.eye(3), (P, 17, 3, 3)).copy(), lidar_valid=np.zeros((P, 17), bool),
            joints=joints, joints_valid=np.ones((P, 17), bool), stature=stature,
        ))
    return frames


def crossing_people(rng: np.random.Generator | None = None):
    """N_PEOPLE people on the corridor, alternate ones walking +x and -x: (positions (P, 2),
    velocities (P, 2), yaw (P,)) at t = 0."""
    p0 = np.stack([np.linspace(1.0, 14.0, N_PEOPLE), np.tile([-0.8, 0.8], N_PEOPLE // 2)], -1)
    vel = np.stack([np.where(np.arange(N_PEOPLE) % 2 == 0, WALK_SPEED_MPS, -WALK_SPEED_MPS), np.zeros(N_PEOPLE)], -1)
    return p0, vel, np.arctan2(vel[:, 1], vel[:, 0])


def warm_tracking(cfg: TrackerConfig | None = None, mle=None, seed: int = 0) -> None:
    """Tracker steps (association, multi-view MLE, IMM predict/update) and the publish-time extrapolation."""
    cfg = cfg if cfg is not None else TrackerConfig(estimate_clock_offsets=False)
    rng = np.random.default_rng(seed)
    tracker = Tracker(cfg, fusion_params(cfg, mle))
    p0, vel, yaw = crossing_people()
    for k in range(WARM_STEPS):
        t = k * FRAME_DT_S
        for frame in synthetic_frames(t, p0 + vel * t, yaw, rng):
            tracker.ingest(frame)
        tracker.step(t + STEP_LAG_S)
        tracker.tracks_at(t + 2 * STEP_LAG_S)


def warm_planning(site=None, seed: int = 0) -> None:
    """Planner steps of the site's planner (default: the proposed MPC with the braking-safe filter)
    with people walking towards the bed."""
    if site is None:
        planner = Planner(RobotConfig(), MPCConfig(), PSFieldConfig(), BaselinesConfig(), HallwayConfig(),
                          safety=SafetyConfig())
        planner.set_route(np.asarray(ROUTE))
    else:
        planner = Planner(site.robot, site.mpc, site.ps_field, site.baselines, site.hallway,
                          method=site.central.planner_method, safety=site.safety)
        planner.set_route(np.asarray(site.central.route, dtype=float))
    rng = np.random.default_rng(seed)
    start = planner.route.at(0.0)[0]  # (2,)
    pose = np.array([start[0], start[1], 0.0])
    ahead = start + np.array([4.0, 0.0])
    humans = np.column_stack([ahead[0] + rng.uniform(0.5, 6.0, N_PEOPLE), ahead[1] + rng.uniform(-1.0, 1.0, N_PEOPLE),
                              np.full(N_PEOPLE, np.pi), np.full(N_PEOPLE, WALK_SPEED_MPS), np.zeros(N_PEOPLE)])
    u = np.zeros(4)
    for k in range(WARM_PLANS):
        res = planner.step(k * planner.mpc_cfg.t_s, pose, u, humans, np.full(N_PEOPLE, POSE_SIGMA[0]))
        u = np.asarray(res.u0, dtype=float)


def warm_central(site=None) -> None:
    """Every compiled kernel of the central layer (see module docstring); `site`: the live process's
    configuration (its tracker, solver and planner settings), None for the defaults."""
    if site is None:
        warm_tracking()
    else:
        warm_tracking(site.tracker, site.perception.mle)
    warm_planning(site)
