"""Warm the edge node's compiled kernels on synthetic frames of its own.

numba compiles a kernel the first time it is called with new argument types
(or loads it from its on-disk cache); a kernel compiled in the middle of a
live run stalls the node for seconds. `warm_edge` runs WARM_FRAMES frames
through a pipeline built like the node's (its own `NodeConfig` and
`PerceptionConfig`, or the default two-camera node below), so every kernel
(back-projection, LiDAR clustering, the column start and the MLE) is called
with the argument types of a live run before the node declares itself alive.

The synthetic scene, in numpy: PEOPLE_PER_CAMERA standing people (template
skeletons, STATURE_M tall) on the floor where each camera's optical axis meets
it, spread LATERAL_SPACING_M apart across the axis; every camera projects all of
them through its calibration (with distortion) and reports those with at least
MIN_VISIBLE_JOINTS joints in its image as keypoint detections (KEYPOINT_SCORE,
box = the visible joints' extent). The LiDAR (if the node has one) sees each
person as points on a vertical cylinder of radius BODY_RADIUS_M around the hip
centre. Nothing here reads the simulator or the benchmarks.
"""

from __future__ import annotations

import numpy as np

from edge_node.camera import CameraGeometry
from edge_node.detectors.base import PERSON, Detections2D
from edge_node.lidar.scan import LidarScan
from edge_node.pipeline import EdgePipeline
from edge_node.pose.anthropometry import template_pose
from schemas.config.perception import PerceptionConfig
from schemas.config.sensors import CameraConfig, LidarConfig, NodeConfig
from schemas.config.world import HallwayConfig
from schemas.geometry import HallwayGeometry

WARM_FRAMES = 3
FRAME_DT_S = 0.1  # stamps of the warm-up frames are k * FRAME_DT_S (s)
PEOPLE_PER_CAMERA = 5
STATURE_M = 1.72
LATERAL_SPACING_M = 0.6  # people side by side across a camera's axis (m)
MIN_VISIBLE_JOINTS = 6  # joints in the image for a camera to report a person
KEYPOINT_SCORE = 0.9  # detector confidence of every keypoint and box
BODY_RADIUS_M = 0.18  # the LiDAR's cylinder around a person (m)
LIDAR_RING_HEIGHTS_M = (0.3, 0.6, 0.9, 1.2, 1.5)  # heights of the cylinder points (m)
LIDAR_POINTS_PER_RING = 12  # points per height on the half facing the sensor
DEFAULT_ROBOT_SIZE = (2.6, 1.0)  # bed length, width (m): the pipeline's default

# the default node: two 720p cameras 1.4 m apart on a bar 3 m up, looking opposite ways along
# the corridor (as deploy/site.toml's isn1), and a 16-beam LiDAR looking down between them
DEFAULT_NODE = NodeConfig(
    id="isn1",
    cameras=[
        CameraConfig(id="isn1/left", resolution=(1280, 720), fx=537.0, fy=537.0, cx=640.0, cy=360.0, k1=-0.085,
                     k2=0.021, position=(7.2, 0.0, 3.0), yaw_deg=180.0, pitch_deg=42.0),
        CameraConfig(id="isn1/right", resolution=(1280, 720), fx=537.0, fy=537.0, cx=640.0, cy=360.0, k1=-0.085,
                     k2=0.021, position=(5.8, 0.0, 3.0), yaw_deg=0.0, pitch_deg=42.0),
    ],
    lidar=LidarConfig(position=(6.5, 0.0, 3.0), vfov_deg=(-70.0, -10.0)),
)


def people_in_view(cams: list[CameraGeometry]) -> np.ndarray:
    """Floor positions (P, 2) of the synthetic people: PEOPLE_PER_CAMERA across each camera's axis."""
    out = []
    for cam in cams:
        axis = cam.R_wc[:, 2]  # the optical axis in the world
        hit = cam.center + axis * (-cam.center[2] / min(axis[2], -1e-6))  # where it meets the floor z = 0
        across = np.array([-axis[1], axis[0]]) / max(np.hypot(axis[0], axis[1]), 1e-9)
        offsets = (np.arange(PEOPLE_PER_CAMERA) - (PEOPLE_PER_CAMERA - 1) / 2) * LATERAL_SPACING_M
        out.append(hit[:2] + offsets[:, None] * across)
    return np.concatenate(out)


def detections(cam: CameraGeometry, joints: np.ndarray, stamp: float) -> Detections2D:
    """Keypoint detections of joints (P, 17, 3) in one camera (see module docstring)."""
    px, ok = cam.project(joints)
    vis = cam.in_image(px, ok)
    keep = vis.sum(axis=1) >= MIN_VISIBLE_JOINTS
    px, vis = px[keep], vis[keep]
    n = int(keep.sum())
    x = np.where(vis, px[..., 0], np.nan)
    y = np.where(vis, px[..., 1], np.nan)
    bbox = np.column_stack([np.nanmin(x, 1), np.nanmin(y, 1), np.nanmax(x, 1), np.nanmax(y, 1)]) if n else np.zeros((0, 4))
    return Detections2D(
        camera_id=cam.id, stamp=stamp, keypoints_px=np.where(vis[..., None], px, 0.0),
        keypoint_score=np.where(vis, KEYPOINT_SCORE, 0.0), keypoint_valid=vis, bbox_px=bbox,
        score=np.full(n, KEYPOINT_SCORE), class_id=np.full(n, PERSON, dtype=np.int64),
    )


def lidar_scan(cfg: LidarConfig, positions: np.ndarray, stamp: float) -> LidarScan:
    """Points on each person's cylinder (the half facing the sensor), world frame."""
    origin = cfg.origin()
    pts = []
    for p in positions:
        facing = np.arctan2(origin[1] - p[1], origin[0] - p[0])
        a = facing + np.linspace(-np.pi / 2, np.pi / 2, LIDAR_POINTS_PER_RING)
        for z in LIDAR_RING_HEIGHTS_M:
            pts.append(np.column_stack([p[0] + BODY_RADIUS_M * np.cos(a), p[1] + BODY_RADIUS_M * np.sin(a),
                                        np.full(a.shape, z)]))
    points = np.concatenate(pts) if pts else np.zeros((0, 3))
    return LidarScan(points, np.full(points.shape[0], -1, dtype=np.int64), origin, stamp, np.radians(cfg.h_res_deg))


def warm_edge(node: NodeConfig | None = None, perception: PerceptionConfig | None = None,
              rects: np.ndarray | None = None, robot_size: tuple[float, float] = DEFAULT_ROBOT_SIZE) -> None:
    """WARM_FRAMES synthetic frames through a pipeline configured like the live node's (see module docstring)."""
    node = node if node is not None else DEFAULT_NODE
    perception = perception if perception is not None else PerceptionConfig()
    rects = rects if rects is not None else HallwayGeometry.from_config(HallwayConfig()).rects
    pipe = EdgePipeline(node, perception, rects, robot_size)
    cams = [CameraGeometry(c) for c in node.cameras]
    positions = people_in_view(cams)
    p = positions.shape[0]
    joints = template_pose(np.full(p, STATURE_M), positions, np.zeros(p))
    for k in range(WARM_FRAMES):
        t = k * FRAME_DT_S
        scan = lidar_scan(node.lidar, positions, t) if node.lidar is not None else None
        pipe.process([detections(cam, joints, t) for cam in cams], scan)
