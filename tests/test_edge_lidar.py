"""LiDAR: ray casting, ROI, clustering that respects the pattern, association, constraints."""

import numpy as np

from edge_node.camera import CameraGeometry
from edge_node.lidar.associate import associate_points, lidar_constraints
from edge_node.lidar.cluster import cluster_points
from edge_node.lidar.roi import roi_mask
from edge_node.pose.anthropometry import template_pose
from schemas.config.perception import LidarPerceptionConfig
from schemas.config.sensors import CameraConfig, LidarConfig
from sim.detector_noise import SimFrame
from sim.lidar import SimLidar

RECTS = np.array([[0.0, 16.0, -1.75, 1.75], [12.5, 16.0, -1.75, 10.0]])
LIDAR = LidarConfig(position=(6.5, 0.0, 3.0), beams=16, vfov_deg=(-70.0, -10.0), h_res_deg=0.4, range_noise_m=0.0)


def _people(xy, yaw=None):
    xy = np.asarray(xy, float)
    yaw = np.zeros(len(xy)) if yaw is None else np.asarray(yaw, float)
    st = np.full(len(xy), 1.75)
    return SimFrame(template_pose(st, xy, yaw), np.arange(len(xy)), st)


def test_ray_casting_hits_bodies_floor_and_walls():
    lidar = SimLidar(LIDAR, RECTS, np.random.default_rng(0))
    empty = lidar.scan(_people(np.zeros((0, 2))), 0.0)
    assert np.all(empty.points[:, 2] > -1e-6) and np.all(empty.points[:, 2] < 3.2 + 1e-6)
    # every return lies on the floor, the ceiling or a wall when nobody is there
    x, y, z = empty.points.T
    on_wall = (np.abs(y - 1.75) < 1e-6) | (np.abs(y + 1.75) < 1e-6) | (np.abs(x) < 1e-6) | (np.abs(x - 16) < 1e-6)
    assert np.all(on_wall | (np.abs(z) < 1e-6) | ((x > 12.5) & (np.abs(x - 12.5) < 1e-6)) | (np.abs(x - 12.5) < 1e-6))
    scan = lidar.scan(_people([[9.0, 0.0]]), 0.0)
    body = scan.points[(scan.points[:, 2] > 0.2) & (np.abs(scan.points[:, 1]) < 1.5) & (np.abs(scan.points[:, 0] - 9.0) < 2.0)]
    assert body.shape[0] > 20
    # the returns are on the body's near side: within its radius of the column through the pelvis
    assert np.all(np.linalg.norm(body[:, :2] - [9.0, 0.0], axis=1) < 0.35)
    assert np.median(body[:, 0]) < 9.0


def test_roi_and_clustering_separate_two_people_and_keep_far_people_whole():
    lidar = SimLidar(LIDAR, RECTS, np.random.default_rng(1))
    scan = lidar.scan(_people([[9.0, -0.6], [9.0, 0.6], [13.5, 0.0]]), 0.0)
    cfg = LidarPerceptionConfig()
    m = roi_mask(scan.points, RECTS, scan.origin, z_min=cfg.z_min_m, z_max=cfg.z_max_m, margin=cfg.wall_margin_m)
    pts = scan.points[m]
    assert pts[:, 2].min() >= cfg.z_min_m
    cl = cluster_points(pts, scan.origin, scan.angular_step_rad, base_m=cfg.cluster_base_m,
                        spacing_factor=cfg.cluster_spacing_factor, min_points=cfg.min_points)
    assert cl.k == 3
    cen = cl.centroid[np.argsort(cl.centroid[:, 0] * 10 + cl.centroid[:, 1])]
    np.testing.assert_allclose(cen[:, :2], [[8.9, -0.6], [8.9, 0.6], [13.4, 0.0]], atol=0.2)
    assert np.all(cl.extent < cfg.max_person_extent_m)


def test_association_by_projection_and_constraints_on_the_right_people():
    cam = CameraGeometry(CameraConfig(id="isn1/right", resolution=(1280, 720), fx=537.0, fy=537.0, cx=640.0,
                                      cy=360.0, position=(5.8, 0.0, 3.0), yaw_deg=0.0, pitch_deg=42.0))
    frame = _people([[9.0, -0.8], [9.5, 0.8]])
    lidar = SimLidar(LIDAR, RECTS, np.random.default_rng(2))
    scan = lidar.scan(frame, 0.0)
    cfg = LidarPerceptionConfig()
    m = roi_mask(scan.points, RECTS, scan.origin, z_min=cfg.z_min_m, z_max=cfg.z_max_m, margin=cfg.wall_margin_m)
    pts = scan.points[m]
    cl = cluster_points(pts, scan.origin, scan.angular_step_rad, base_m=cfg.cluster_base_m,
                        spacing_factor=cfg.cluster_spacing_factor, min_points=cfg.min_points)
    px, ok = cam.project(frame.joints)
    boxes = np.array([[p[:, 0].min() - 10, p[:, 1].min() - 20, p[:, 0].max() + 10, p[:, 1].max() + 10] for p in px])
    # camera estimates are off in depth (the camera's weak direction) but in the right order
    est = np.array([[9.3, -0.8], [9.2, 0.8]])
    owner = associate_points(pts, cl, [cam], np.array([1, 0]), np.array([0, 0]), boxes[::-1], est, cfg)
    for person, truth in ((0, [9.0, -0.8]), (1, [9.5, 0.8])):
        mine = pts[owner == person]
        assert mine.shape[0] > 10
        assert np.linalg.norm(np.median(mine[:, :2], axis=0) - truth) < 0.3
    init = frame.joints + np.array([0.25, 0.0, 0.0])  # start 25 cm too deep
    mean, cov, valid = lidar_constraints(pts, owner, 2, scan.origin, init, cfg)
    assert valid[:, [5, 6, 11, 12]].all() and not valid[:, 15].any()
    # the constraint pulls the torso back to its true depth
    for p in range(2):
        err_init = np.abs(init[p, [5, 6, 11, 12], 0] - frame.joints[p, [5, 6, 11, 12], 0]).mean()
        err_lidar = np.abs(mean[p, [5, 6, 11, 12], 0] - frame.joints[p, [5, 6, 11, 12], 0]).mean()
        assert err_lidar < 0.5 * err_init
    assert np.all(np.linalg.eigvalsh(cov[valid]) > 0)


def test_two_people_in_one_cluster_split_between_them():
    """Side by side, 40 cm apart, two people are one LiDAR cluster: both match it (the second joins
    the cluster the first was assigned) and its points go to the nearer person's estimate."""
    cam = CameraGeometry(CameraConfig(id="isn1/right", resolution=(1280, 720), fx=537.0, fy=537.0, cx=640.0,
                                      cy=360.0, position=(5.8, 0.0, 3.0), yaw_deg=0.0, pitch_deg=42.0))
    truth = np.array([[9.0, -0.2], [9.0, 0.2]])
    frame = _people(truth)
    scan = SimLidar(LIDAR, RECTS, np.random.default_rng(2)).scan(frame, 0.0)
    cfg = LidarPerceptionConfig()
    m = roi_mask(scan.points, RECTS, scan.origin, z_min=cfg.z_min_m, z_max=cfg.z_max_m, margin=cfg.wall_margin_m)
    pts = scan.points[m]
    cl = cluster_points(pts, scan.origin, scan.angular_step_rad, base_m=cfg.cluster_base_m,
                        spacing_factor=cfg.cluster_spacing_factor, min_points=cfg.min_points)
    assert cl.k == 1
    px, _ = cam.project(frame.joints)
    boxes = np.array([[p[:, 0].min() - 10, p[:, 1].min() - 20, p[:, 0].max() + 10, p[:, 1].max() + 10] for p in px])
    owner = associate_points(pts, cl, [cam], np.array([0, 1]), np.array([0, 0]), boxes, truth + [0.1, 0.0], cfg)
    for person in range(2):
        mine = pts[owner == person]
        assert mine.shape[0] > 20
        assert np.all(np.sign(mine[:, 1]) == np.sign(truth[person, 1]))  # split at the midline
    assert np.all(owner[cl.labels >= 0] >= 0)
